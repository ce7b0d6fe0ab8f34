"""Fast in-process simulator: single integrators (optional first-order velocity lag) at the mission rate.

It runs the very controller object and coverage step the bridge flies with.
Observers receive every tick's record, so the same loop feeds tests, figures
and run directories.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from tqdm import tqdm

from mission.coverage.step import TickRecord, kinematic_ticks
from mission.scenario import Scenario


class Observer(Protocol):
    def record(self, rec: TickRecord) -> None: ...


@dataclass
class Trace:
    """In-memory record of a simulated mission."""

    t: list = field(default_factory=list)
    J: list = field(default_factory=list)
    j_near: list = field(default_factory=list)
    p: list = field(default_factory=list)
    v: list = field(default_factory=list)
    I: list = field(default_factory=list)
    slack: list = field(default_factory=list)
    failures: int = 0

    def record(self, rec: TickRecord) -> None:
        self.t.append(rec.t)
        self.J.append(rec.J)
        self.j_near.append(rec.j_near)
        self.p.append(rec.p.copy())
        self.v.append(rec.v.copy())
        self.I.append(rec.cmd.I)
        self.slack.append(rec.cmd.slack)
        self.failures += not rec.cmd.solved

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("t", "J", "j_near", "p", "v", "I", "slack")}


def simulate(sc: Scenario, observers: Sequence[Observer], duration: float | None = None,
             progress: bool = False) -> int:
    """Fly the scenario; returns the number of ticks. psi integrates over each tick's dt."""
    m = sc.mission
    dt = m.run.dt
    duration = m.run.duration if duration is None else duration
    n_ticks = int(round(duration / dt))
    end_J = m.run.end_fraction * sc.state.J0
    bar = tqdm(total=n_ticks, unit="tick", disable=not progress, mininterval=0.5, desc=m.name)
    k = 0
    for rec in kinematic_ticks(sc.step(), sc.start, dt, n_ticks, m.run.velocity_lag):
        k = rec.k
        for o in observers:
            o.record(rec)
        if end_J >= rec.J:
            break
        if k % 20 == 0:
            bar.update(min(20, n_ticks - bar.n))
    bar.close()
    return k
