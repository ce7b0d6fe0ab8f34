"""The plan a fleet flies, chosen before take-off by simulating the candidates on the mission's own psi0.

On this J a drone removes exposure at a fixed rate whatever its speed (delta * 2 pi sigma^2 of
exposure-area per second), so the time to a coverage target is set by where that exposure
lands: lanes at the speed limit waste little, and the coverage controller's local ascent wins
only where importance is concentrated. Rather than guess, the planner tries them:

- candidates: AACC (the mission's controller) and lane plans over the field's footprint, lanes
  along the rows and the crosshatch, at every distinct lane count whose spacing lies in
  [1, 3.5] sigma (the surveys a user would fly: the sweep ``compare`` makes, and finer);
- screening: each lane plan's path, flown at the speed limit, lays its exposure on psi in one
  batch (summed per cell, no Voronoi split: slightly optimistic where two drones meet);
- the best ``plan.exact`` of them, and AACC, are then flown exactly (the tick, controller and
  safety filter a flight uses) on a copy of psi, each only as long as it could still win; the
  first to J <= target J0 is chosen, else the lowest J at the horizon.

A lane plan is flown by the coverage controller as its nominal input with the barrier off (the
QP is the safety filter: box, collisions, speed); once a drone's lanes are flown AACC goes on.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from mission.config import FlightConfig, Mission
from mission.coverage.controller import CoverageController, safety_filter
from mission.coverage.grid import Box, Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import Stencil
from mission.coverage.paths import PathFollower
from mission.coverage.step import CoverageStep, Dynamics, kinematic_ticks
from mission.plans.survey import Area, Footprint, LanePlan, Pattern, survey_paths
from mission.vehicle.response import Lanes, OffboardResponse, Steering, fly_lanes
from mission.vehicle.waypoints import SETTLE_S, fly_missions


class Planned(Protocol):
    """What planning reads of a mission's scenario (mission.scenario.Scenario is one): planning takes these,
    not the scenario's module."""

    mission: Mission
    field: Box
    flight_box: Box
    grid: Grid
    state: ImportanceState
    stencil: Stencil
    controller: CoverageController

    @property
    def start(self) -> np.ndarray: ...

    def footprint(self) -> Footprint: ...

SPACING_RANGE = (1.0, 3.5)        # x sigma: the lane spacings tried
_SCREEN_CUTOFF = 1e-5             # sensing below this is left out of the screening model
# AACC is chaotic under PX4's position wander: on the tests' small orchard with trajectory setpoints one draw
# predicted it anywhere in 38.6-50.7 s (20 draws, mean 43.6 s), its flights took 38.5-57.1 s (mean 46.5 s), and
# the one draw every plan was compared under chose it when lucky, over lanes flown at 43 s. Its mean over these
# draws ranks it.
AACC_DRAWS = 5
_CLOSE = 0.02                     # screened this much behind the best: not flown exactly
_CHUNK_S = 2.0                    # s of flight per batch of the screening model
_IMPORTANT = 0.01                 # of psi's richest cell: where lanes over the importance go


def survey(sc: Planned, pattern: Pattern, spacing: float) -> Choice:
    """The plain survey a user would fly (lanes ``spacing`` apart over the field's footprint), holding at its end."""
    m = sc.mission
    lp = LanePlan(pattern, spacing, survey_paths(sc.field, m.fleet.n, spacing, pattern, sc.footprint()), "hold")
    return Choice(f"survey {lp.label}", lp, None)


@dataclass
class Choice:
    """The chosen plan (None: AACC alone) and what every candidate did."""

    label: str
    plan: LanePlan | None
    t_target: float | None          # s to J <= target J0 in the exact rollout (None: not within the horizon)
    candidates: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    def describe(self, target: float) -> str:
        """One line for the operator: what was chosen, how fast it simulated, how long the choice took."""
        if not self.candidates:
            return f"plan: {self.label}"
        reach = (f"to {100 * target:g} % of J0 in {self.t_target:.1f} s simulated" if self.t_target is not None
                 else f"no candidate reached {100 * target:g} % of J0 within the duration")
        return f"plan: {self.label} ({reach}; {len(self.candidates)} candidates in {self.wall_s:.1f} s)"

    def summary(self) -> dict:
        return {"chosen": self.label, "t_target_s": self.t_target, "wall_s": round(self.wall_s, 2),
                "candidates": self.candidates}


def spacings(width: float, sigma: float) -> list[float]:
    """The spacing of each distinct lane count of a strip ``width`` wide within SPACING_RANGE sigma."""
    lo, hi = SPACING_RANGE[0] * sigma, SPACING_RANGE[1] * sigma
    ks = range(max(1, int(np.ceil(width / hi - 1e-9))), int(np.floor(width / lo + 1e-9)) + 1)
    return [width / k for k in ks]


def importance_area(grid: Grid, psi: np.ndarray, flight_box: Box) -> Footprint:
    """Where psi holds at least _IMPORTANT of its richest cell's importance, inside the flight box: it reaches
    past the field, since the field's edges are seen at an angle from outside it."""
    inside = flight_box.contains(grid.centres()).reshape(grid.shape)
    return Footprint(grid, (psi.reshape(grid.shape) >= _IMPORTANT * float(psi.max())) & inside)


def lane_plans(field_box: Box, footprint: Footprint, n: int, sigma: float) -> list[LanePlan]:
    """Lanes and crosshatch at every distinct lane count, centred in the drones' strips over the field
    (duplicates, same paths, kept once)."""
    wx, wy = (field_box.x1 - field_box.x0) / n, (field_box.y1 - field_box.y0) / n
    out: list[LanePlan] = []
    seen: set[bytes] = set()
    sweeps: list[tuple[Pattern, tuple[float, ...]]] = [("lanes", (wx,)), ("crosshatch", (wx, wy))]
    for pattern, widths in sweeps:
        for s in sorted(s for w in widths for s in spacings(w, sigma)):
            paths = survey_paths(field_box, n, s, pattern, footprint)
            key = b"".join(p.tobytes() for p in paths) + pattern.encode()
            if key not in seen:
                seen.add(key)
                out.append(LanePlan(pattern, s, paths))
    return out


def placements(lp: LanePlan, field_box: Box, footprint: Footprint, importance: Footprint, n: int) -> list[LanePlan]:
    """The same pattern and spacing placed otherwise: from edge to edge instead of centred in the strips, and
    over where psi reaches past the field (``importance``) instead of over the field; the ones whose paths
    differ from ``lp``'s."""
    areas: list[tuple[Area, Box, Footprint]] = [("field", field_box, footprint)]
    wide = importance.bounds()
    if wide is not None and wide != field_box:
        areas.append(("importance", wide, importance))
    out = []
    for area, box, fp in areas:
        for edges in (False, True):
            if (area, edges) != (lp.area, lp.edges):
                paths = survey_paths(box, n, lp.spacing, lp.pattern, fp, edges)
                if len(paths) != len(lp.paths) or any(a.shape != b.shape or not np.allclose(a, b)
                                                      for a, b in zip(paths, lp.paths)):
                    out.append(LanePlan(lp.pattern, lp.spacing, paths, edges=edges, area=area))
    return out


def flown_track(plan: LanePlan, start: np.ndarray, u_max: float, dt: float, n_ticks: int,
                dynamics: Dynamics, lookahead: float) -> tuple[np.ndarray, int]:
    """The positions (n_ticks, N, 2) of vehicles with ``dynamics`` flying the plan, as they report them (a
    ``reported`` method of the dynamics: OffboardResponse's wander), steered on that + v lookahead (a flight's
    track, not the paths'), and the tick after which the plan is done. PX4's response (OffboardResponse)
    flies compiled, the same arithmetic (mission.vehicle.response.fly_lanes)."""
    f = PathFollower(plan.paths, u_max, dt)
    if isinstance(dynamics, OffboardResponse):
        steering = Steering(float(u_max), float(dt), float(lookahead))
        track, last = fly_lanes(Lanes(f.way, f.lengths.astype(np.int64)), start, steering, dynamics, n_ticks)
        return track[:last], last
    report = getattr(dynamics, "reported", None)
    p = np.asarray(start, float).copy()
    seen, v = p, np.zeros_like(p)
    track = np.empty((n_ticks, len(p), 2))
    for k in range(n_ticks):
        track[k] = seen
        u = f.command(seen + lookahead * v)
        if f.done():
            return track[:k + 1], k + 1
        v = dynamics(v, u, dt)
        p = p + v * dt
        seen = report(p, v, dt) if report is not None else p
    return track, n_ticks


def screen(plan: LanePlan, stencil: Stencil, psi: np.ndarray, start: np.ndarray, u_max: float, dt: float,
           delta: float, horizon: float, target: float, dynamics: Callable[[], Dynamics] | None = None,
           lookahead: float = 0.0) -> tuple[float | None, float]:
    """(time to J <= target, J at the end of the screened flight) of a lane plan, by batch exposure; the
    flight is screened up to ``horizon`` only."""
    n_ticks = int(round(horizon / dt))
    if dynamics is None:
        track, last = PathFollower(plan.paths, u_max, dt).track(start, n_ticks)
    else:
        track, last = flown_track(plan, start, u_max, dt, n_ticks, dynamics(), lookahead)
    left = psi.copy()
    chunk = max(1, int(round(_CHUNK_S / dt)))
    j_prev, t_prev = float(psi.sum()), 0.0
    for k0 in range(0, last, chunk):
        idx, l = stencil.footprint(track[k0:k0 + chunk].reshape(-1, 2))
        dose = np.bincount(idx.ravel(), weights=l.ravel(), minlength=psi.size)
        cells = np.flatnonzero(dose)
        old = left[cells]
        left[cells] = old * np.exp(-dose[cells] * (delta * dt))
        j = j_prev - float(np.sum(old - left[cells]))
        t = min(k0 + chunk, last) * dt
        if j <= target:                    # linear within the chunk
            return t_prev + (t - t_prev) * (j_prev - target) / max(j_prev - j, 1e-300), j
        j_prev, t_prev = j, t
    return None, j_prev


def fly_exactly(sc: Planned, plan: LanePlan | None, psi: np.ndarray, horizon: float, target: float,
                dynamics: Callable[[], Dynamics] | None = None, lookahead: float = 0.0,
                flight: FlightConfig | None = None,
                missions: dict[str, float] | None = None, draw: int = 0) -> tuple[float | None, float]:
    """(time to J <= target, J at the end) of the mission flown with ``plan`` on a copy of psi, stopping at
    ``horizon``: the tick, controller and safety filter of the run (a ``flight``'s, with its vehicles'
    dynamics, when given). ``missions``: the autopilot's parameters, where each vehicle's lanes are flown as
    its own mission (plan.execution = "mission"): PX4's waypoint trajectory until every vehicle has flown its
    lanes and settled (mission.vehicle.waypoints), then the controller from there, as a flight goes on.
    ``draw``: which draw of the dynamics' position wander (OffboardResponse.redraw)."""
    m = sc.mission
    dt, n_ticks = m.run.dt, int(round(horizon / m.run.dt))
    ctrl = safety_filter(m, sc.flight_box, m.fleet.n, sc.controller.nominal, flight)
    ctrl.follow(plan, dt)
    state = ImportanceState(sc.grid, psi, m.sensing.delta, m.importance.update)
    step = CoverageStep(state, sc.stencil, ctrl, ctrl.gamma, m.sensing.sigma, m.sensing.delta, 1 << 30)
    j = state.J
    start, k0 = sc.start, 0
    if plan is not None and missions is not None and ctrl.plan is not None:
        track, done = fly_missions(plan.paths, sc.start, m.fleet.u_max, missions, dt, n_ticks)
        k0 = min(n_ticks, int(done.max()) + int(round(SETTLE_S / dt)))
        for k in range(k0):
            here = track[min(k, len(track) - 1)]
            ahead = track[min(k + 1, len(track) - 1)]
            rec = step(k * dt, dt, here, (ahead - here) / dt, command=False)
            j = rec.J
            if j <= target:
                return rec.t, j
        ctrl.plan.finish()
        start = track[min(k0, len(track) - 1)]
    dyn = None if dynamics is None else dynamics()
    if draw and isinstance(dyn, OffboardResponse):
        dyn.redraw(draw)
    flown: Dynamics | None = dyn
    if isinstance(dyn, OffboardResponse):
        response = dyn

        def flown(v: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
            # a flight inverts PX4's velocity loop while the plan's lanes are flown (fleet_bridge.steering)
            response.on_lanes = ctrl.on_plan
            return response(v, u, dt)
    for rec in kinematic_ticks(step, start, dt, n_ticks - k0, m.run.velocity_lag, flown, lookahead,
                               getattr(dyn, "reported", None), t0=k0 * dt):
        j = rec.J
        if j <= target:
            return rec.t, j
    return None, j


def _aacc_mean(sc: Planned, psi: np.ndarray, horizon: float, limit: float, target: float,
               dynamics: Callable[[], Dynamics] | None, lookahead: float, flight: FlightConfig | None,
               missions: dict[str, float] | None, row: dict) -> tuple[float | None, float]:
    """AACC's time to the target: the mean over AACC_DRAWS draws of the position wander (one draw without a
    wander), or None. A first draw that does not beat ``limit`` loses, as before; one that does is checked by
    the others, each flown only as far as could still bring the mean under ``limit`` (a lucky draw no longer
    wins; an unlucky one leaves a lane plan, whose prediction holds). The draws' times go in ``row``."""
    probe = None if dynamics is None else dynamics()
    draws = AACC_DRAWS if isinstance(probe, OffboardResponse) and probe.wander_per_ms > 0 else 1
    ts: list[float] = []
    for k in range(draws):
        # the mean stays under limit only while this draw ends before draws * limit less the others' sum
        reach = limit if k == 0 else min(horizon, draws * limit - sum(ts))
        t, j = fly_exactly(sc, None, psi, reach, target, dynamics, lookahead, flight, missions, draw=k)
        if t is None:
            break
        ts.append(t)
    if draws > 1:
        row["draws_t_s"] = [round(t, 2) for t in ts]
    return (float(np.mean(ts)) if len(ts) == draws else None), j


def choose(sc: Planned, progress: Callable[[str], None] | None = None,
           dynamics: Callable[[], Dynamics] | None = None, lookahead: float = 0.0,
           flight: FlightConfig | None = None, missions: dict[str, float] | None = None) -> Choice:
    """The fastest of AACC and the lane plans to J <= plan.target J0 within the mission's duration; for a
    flight, with its vehicles' ``dynamics`` (a factory: each rollout gets fresh ones) and look-ahead, and the
    autopilot's parameters where lanes are flown as ``missions`` (the exact stage flies them so; screening
    ranks the plans as offboard flights)."""
    t0 = time.perf_counter()
    m = sc.mission
    psi = sc.state.psi.copy()
    J0 = sc.state.J0
    target = m.plan.target * J0
    horizon = m.run.duration
    say = progress or (lambda text: None)
    plans = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)
    say(f"planning: screening {len(plans)} lane plans")
    stencil = Stencil(sc.grid, m.sensing.sigma, cutoff=_SCREEN_CUTOFF)
    rows: list[dict] = []              # one per plan, in order; AACC's last
    found: list[float] = []            # screened times so far: a plan slower than the exact-th best stops there

    def screened(lps: list[LanePlan]) -> None:
        for lp in lps:
            limit = sorted(found)[m.plan.exact - 1] if len(found) >= m.plan.exact else horizon
            t, j = screen(lp, stencil, psi, sc.start, m.fleet.u_max, m.run.dt, m.sensing.delta, limit, target,
                          dynamics, lookahead)
            row: dict = {"plan": lp.label, "screened_t_s": None if t is None else round(t, 2)}
            if t is not None:
                found.append(t)
            elif limit < horizon:
                row["screened_to_s"] = round(limit, 2)
            row["screened_J"] = round(j / J0, 4)
            rows.append(row)

    def ranking() -> list[int]:
        return sorted(range(len(plans)), key=lambda i: (rows[i]["screened_t_s"] or np.inf, rows[i]["screened_J"]))
    screened(plans)
    # the best few placed otherwise too (edge to edge, over the importance past the field): tried on the
    # best spacings only, so planning takes a few more screenings, not four times as many
    importance = importance_area(sc.grid, psi, sc.flight_box)
    more = [v for i in ranking()[:m.plan.exact] if rows[i]["screened_t_s"] is not None
            for v in placements(plans[i], sc.field, sc.footprint(), importance, m.fleet.n)]
    if more:
        say(f"planning: screening {len(more)} other placements of the best")
        plans = plans + more
        screened(more)
    rows.append({"plan": "aacc"})
    ranked = ranking()
    first = rows[ranked[0]]["screened_t_s"] if ranked else None
    # a close second is flown too (the screening is approximate); one well behind is not
    finalists = [i for k, i in enumerate(ranked[:m.plan.exact])
                 if k == 0 or first is None or (rows[i]["screened_t_s"] or np.inf) <= first * (1 + _CLOSE)]
    finalists.append(len(plans))       # AACC
    say(f"planning: flying {len(finalists)} candidates exactly")
    best: tuple[float, float] | None = None
    chosen: LanePlan | None = None
    for i in finalists:
        cand = plans[i] if i < len(plans) else None
        limit = horizon if best is None or not np.isfinite(best[0]) else best[0]
        if cand is None:
            t, j = _aacc_mean(sc, psi, horizon, limit, target, dynamics, lookahead, flight, missions, rows[i])
        else:
            t, j = fly_exactly(sc, cand, psi, limit, target, dynamics, lookahead, flight, missions)
        row = rows[i]
        row["t_target_s"] = None if t is None else round(t, 2)
        if t is None and limit < horizon:
            row["stopped_at_s"] = round(limit, 2)     # could no longer win
            continue
        row["J_end"] = round(j / J0, 4)
        key = (np.inf if t is None else t, j)
        if best is None or key < best:
            best, chosen = key, cand
    assert best is not None
    return Choice("aacc" if chosen is None else chosen.label, chosen, None if not np.isfinite(best[0]) else best[0],
                  rows, time.perf_counter() - t0)
