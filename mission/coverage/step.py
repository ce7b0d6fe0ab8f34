"""One coverage tick, the same for the simulator, flights, replay and the benchmark.

A tick is: psi decays over the elapsed dt as seen from the positions of the
drones that were observing at the previous tick (exact for positions held
over dt), the local view of the reported positions is built, the planner
commands (on the same or on predicted positions), and one typed record comes
out. The snapshot cadence lives here too, so every run directory gets psi
snapshots at the same ticks whatever produced them.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mission.coverage.controller import Command
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import LocalView, Stencil
from mission.coverage.rows import coverage_terms


class Planner(Protocol):
    """What gives velocities for a tick: the coverage controller or a survey."""

    def command(self, positions: np.ndarray, state: ImportanceState, view: LocalView,
                now: np.ndarray | None = None, others: np.ndarray | None = None) -> Command: ...


@dataclass(frozen=True)
class TickRecord:
    """What one tick saw and decided, for the drones that took part in it."""

    k: int                 # tick number from the start of this step sequence
    t: float               # mission time, s
    J: float               # total importance after this tick's decay
    p: np.ndarray          # (N, 2) reported positions, field frame
    v: np.ndarray          # (N, 2) reported velocities
    cmd: Command
    j_near: np.ndarray     # (N,) importance within 2 sigma of each drone
    snapshot: bool         # a psi snapshot is due at this tick

    def expanded(self, index: list[int] | np.ndarray, n: int) -> TickRecord:
        """The record over a fleet of n, this tick's drones at ``index``, the others NaN (not taking part)."""
        index = np.asarray(index, dtype=int)

        def put(a: np.ndarray, fill: float = np.nan) -> np.ndarray:
            out = np.full((n, *a.shape[1:]), fill)
            out[index] = a
            return out

        c = self.cmd
        cmd = Command(u=put(c.u, 0.0), I=put(c.I), h=put(c.h), slack=put(c.slack), u_nom=put(c.u_nom, 0.0),
                      solved=c.solved)
        return TickRecord(self.k, self.t, self.J, put(self.p), put(self.v), cmd, put(self.j_near), self.snapshot)


class CoverageStep:
    """The tick sequence of one mission: holds the observing view between ticks and the tick count."""

    def __init__(self, state: ImportanceState, stencil: Stencil, planner: Planner,
                 gamma: Callable[[ImportanceState], float],
                 sigma: float, delta: float, snapshot_every: int):
        self.state = state
        self.stencil = stencil
        self.planner = planner
        self._gamma = gamma
        self.sigma, self.delta = sigma, delta
        self.snapshot_every = max(1, snapshot_every)
        self.k = 0
        self._observed: LocalView | None = None

    def __call__(self, t: float, dt: float, p: np.ndarray, v: np.ndarray, *,
                 steer: np.ndarray | None = None, observing: np.ndarray | None = None,
                 planner: Planner | None = None, command: bool = True, others: np.ndarray | None = None,
                 others_steer: np.ndarray | None = None) -> TickRecord:
        """One tick at mission time t, dt after the previous one.

        ``steer``: positions to command on (a flight's look-ahead), default p. ``observing``: each drone's
        share of its modelled exposure from now until the next tick, in [0, 1] (mission.camera.sensing.exposure;
        default 1 for all; 0 leaves it out of the partition). ``planner``: this tick's planner
        (a flight rebuilds it when a vehicle leaves). ``command=False``: no planner, only the
        coverage terms (a replay). ``others``: drones flown by other bridges on the same field, where they are
        (and ``others_steer``, where they will be when ours are at ``steer``): they take their Voronoi share of
        the cells, so psi decays here only by our own drones' share (theirs comes from their bridges).
        """
        st = self.state
        if self._observed is not None:
            st.decay(self._observed, dt)
        p = np.asarray(p, dtype=float)
        view = self._view(p, others)
        if command:
            plan = planner or self.planner
            ahead = others if others_steer is None else others_steer
            cmd = (plan.command(p, st, view, others=others) if steer is None else
                   plan.command(steer, st, self._view(steer, ahead), now=p, others=ahead))
        else:
            cmd = self._passive(view)
        self._observed = self._observing(p, view, observing, others)
        rec = TickRecord(self.k, t, st.J, p, np.asarray(v, dtype=float), cmd, st.j_near(view),
                         self.k % self.snapshot_every == 0)
        self.k += 1
        return rec

    def _view(self, p: np.ndarray, others: np.ndarray | None) -> LocalView:
        """Our drones' view, the other bridges' drones taking part in the Voronoi split only."""
        if others is None or not len(others):
            return self.stencil.view(p)
        n = len(p)
        return LocalView(*(a[:n] for a in self.stencil.view(np.vstack([p, others]))))

    def _observing(self, p: np.ndarray, view: LocalView, weight: np.ndarray | None,
                   others: np.ndarray | None = None) -> LocalView | None:
        """The view psi decays through until the next tick: the drones that observe at all, each one's
        sensing scaled by its share."""
        if weight is None:
            return view
        w = np.asarray(weight, dtype=float)
        seen = w > 0.0
        if not seen.any():
            return None
        out = view if seen.all() else self._view(p[seen], others)
        if np.any(w[seen] < 1.0):
            out = out._replace(l=out.l * w[seen][:, None])
        return out

    def _passive(self, view: LocalView) -> Command:
        n = view.idx.shape[0]
        I = coverage_terms(view, self.state.psi, self.sigma, self.delta).rate
        return Command(u=np.zeros((n, 2)), I=I, h=I - self._gamma(self.state), slack=np.full(n, np.nan),
                       u_nom=np.zeros((n, 2)), solved=True)


class Dynamics(Protocol):
    """How the drones' velocities answer the commanded ones: ``v = dynamics(v, u, dt)`` (e.g. a PX4's)."""

    def __call__(self, v: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray: ...


def kinematic_ticks(step: CoverageStep, start: np.ndarray, dt: float, n_ticks: int, lag: float = 0.0,
                    dynamics: Dynamics | None = None, lookahead: float = 0.0,
                    report: Callable[[np.ndarray, np.ndarray, float], np.ndarray] | None = None,
                    t0: float = 0.0) -> Iterator[TickRecord]:
    """Ticks 0..n_ticks of drones that fly what they are commanded: single integrators with a first-order
    velocity ``lag``, or the given ``dynamics``; ``lookahead`` s: the planner steers on p + v lookahead, as a
    flight does; ``report(p, v, dt)``: where they say they are (what the coverage and the steering see; e.g.
    OffboardResponse.reported), else where they are; ``t0``: the mission time of tick 0. The simulator's loop
    and the planner's rollouts. Each record carries the velocity flown from its tick on (what a vehicle would
    report next)."""
    alpha = 1.0 - math.exp(-dt / lag) if lag > 0 else 1.0
    p = np.asarray(start, dtype=float).copy()
    v = np.zeros_like(p)
    seen = p
    for k in range(n_ticks + 1):
        rec = step(t0 + k * dt, dt, seen, v, steer=seen + lookahead * v if lookahead else None)
        v = dynamics(v, rec.cmd.u, dt) if dynamics is not None else v + alpha * (rec.cmd.u - v)
        yield dataclasses.replace(rec, v=v)
        p = p + v * dt
        seen = report(p, v, dt) if report is not None else p
