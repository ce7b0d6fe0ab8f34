"""Planning before take-off (mission/plans/planner.py): the plan chosen is the one that flies, it is never slower
than the surveys a user would fly, and it is flown through the safety filter."""
import json

import numpy as np
import pytest

from fleet_bridge.compare import SURVEY_SPACINGS, planner_scenario
from fleet_bridge.flight import demo, plan_for_flight
from mission.config import FlightConfig, MissionError, load_mission
from mission.coverage.grid import Box
from mission.coverage.metrics import min_separation
from mission.coverage.paths import PathFollower
from mission.plans.planner import AACC_DRAWS, importance_area, lane_plans, placements, spacings
from mission.plans.survey import lanes, survey_paths
from mission.sources import scenario_for
from sim.simulator import Trace, simulate

from .test_bridge import events, read_ts

SMALL = {"name": "small-orchard", "field": {"x": [0.0, 30.0], "y": [0.0, 30.0]},
         "fleet": {"start": [[4.0, 1.0], [8.0, 1.0], [12.0, 1.0]]}, "run": {"duration": 150.0}}


def mission(**over):
    return load_mission(preset="orchard", overrides={**SMALL, **over})


def t10(sc) -> float:
    tr = Trace()
    simulate(sc, [tr])
    J = np.array(tr.J) / sc.state.J0
    hit = np.flatnonzero(J <= 0.1)
    return float(np.array(tr.t)[hit[0]]) if hit.size else np.inf


def test_the_plan_chosen_is_the_one_that_flies_and_no_survey_of_the_sweep_is_faster():
    m = mission()
    sc = scenario_for(m)
    choice = sc.plan_flight()
    assert choice is not None and choice.t_target is not None
    flown = t10(sc)
    assert flown == pytest.approx(choice.t_target, abs=1e-9)          # deterministic: planned is flown
    surveys = [t10(planner_scenario(m, pattern, spacing=k * m.sensing.sigma))
               for pattern in ("survey", "crosshatch") for k in SURVEY_SPACINGS]
    assert np.isfinite(min(surveys)) and flown <= min(surveys)
    # AACC was flown too, and the candidates say what each did
    labels = [r["plan"] for r in choice.candidates]
    assert "aacc" in labels and len(labels) == len(set(labels)) > 10
    exact = [r for r in choice.candidates if r.get("t_target_s") is not None]
    assert min(r["t_target_s"] for r in exact) == pytest.approx(choice.t_target, abs=0.01)


def test_a_lucky_draw_of_the_wander_does_not_choose_aacc():
    """With PX4's trajectory response AACC is chaotic under the position wander: its first draw beats the lanes
    here, its mean over AACC_DRAWS draws does not, and the lanes are chosen (their flights hold to their
    prediction; AACC's took 46.5 s on average against the 41.85 s one draw promised)."""
    sc = scenario_for(mission())
    choice = plan_for_flight(sc, FlightConfig(end_fraction=0.1, time_limit=150, setpoint="trajectory"))
    assert choice is not None and choice.label != "aacc" and choice.t_target is not None
    aacc = next(r for r in choice.candidates if r["plan"] == "aacc")
    draws = aacc["draws_t_s"]        # each flown as far as the mean could still win: the last one may stop short
    assert 1 < len(draws) <= AACC_DRAWS and len(set(draws)) == len(draws) and draws[0] < choice.t_target
    assert aacc["t_target_s"] is None if len(draws) < AACC_DRAWS else aacc["t_target_s"] > choice.t_target


def test_screening_predicts_the_exact_rollout():
    sc = scenario_for(mission())
    choice = sc.plan_flight()
    row = next(r for r in choice.candidates if r["plan"] == choice.label)
    assert row["screened_t_s"] == pytest.approx(row["t_target_s"], rel=0.02)


def test_the_planner_is_a_mission_key(tmp_path):
    """A mission file naming no planner is planned (auto); ifac2022 keeps the seed's controller alone."""
    f = tmp_path / "m.toml"
    f.write_text("[fleet]\nstart = [[1.0, 1.0], [4.0, 1.0]]\n")
    assert load_mission(path=f).plan.planner == "auto"
    assert load_mission(preset="ifac2022").plan.planner == "aacc"
    assert load_mission(preset="orchard").plan.planner == "auto"
    f.write_text("[fleet]\nstart = [[1.0, 1.0]]\n[plan]\nplanner = \"fastest\"\n")
    with pytest.raises(MissionError, match="plan.planner"):
        load_mission(path=f)


def test_a_survey_is_a_mission_key_and_holds_at_its_end():
    m = mission(plan={"planner": "crosshatch", "spacing": 3.0}, run={"duration": 120.0})
    sc = scenario_for(m)
    choice = sc.plan_flight()
    assert choice.label == "survey crosshatch 3 m" and not choice.candidates
    tr = Trace()
    simulate(sc, [tr])
    v = np.array(tr.v)
    assert sc.controller.plan.done() and np.all(v[-10:] == 0)


def test_aacc_missions_are_not_planned():
    sc = scenario_for(mission(plan={"planner": "aacc"}))
    assert sc.plan_flight() is None and sc.plan is None


def test_lane_counts_cover_the_sweep():
    """Every spacing of compare's sweep gives paths that one of the planner's candidates has."""
    m = mission()
    sc = scenario_for(m)
    cands = {(lp.pattern, b"".join(p.tobytes() for p in lp.paths))
             for lp in lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)}
    for pattern in ("lanes", "crosshatch"):
        for k in SURVEY_SPACINGS:
            paths = survey_paths(sc.field, m.fleet.n, k * m.sensing.sigma, pattern, sc.footprint())
            assert (pattern, b"".join(p.tobytes() for p in paths)) in cands
    assert spacings(20.0, 1.0) == pytest.approx([20.0 / k for k in range(6, 21)])


def test_lanes_from_edge_to_edge_put_the_field_edges_under_a_lane():
    """Centred lanes keep half a spacing in from each strip's edges; edge to edge, the same spacing reaches
    both edges of the area with one lane more, split between the drones as evenly as it goes."""
    box = Box(0.0, 30.0, 0.0, 40.0)
    centred = [np.unique(w[:, 0]) for w in lanes(box, 3, 2.5)]
    edges = [np.unique(w[:, 0]) for w in lanes(box, 3, 2.5, edges=True)]
    assert [len(c) for c in centred] == [4, 4, 4] and [len(c) for c in edges] == [5, 4, 4]
    allc, alle = np.concatenate(centred), np.concatenate(edges)
    assert allc[0] == pytest.approx(1.25) and allc[-1] == pytest.approx(28.75)
    assert alle[0] == pytest.approx(0.0) and alle[-1] == pytest.approx(30.0)
    assert np.diff(alle) == pytest.approx(np.full(12, 2.5))
    assert all(w[0, 1] == 0.0 and w[1, 1] == 40.0 for w in lanes(box, 3, 2.5, edges=True))   # serpentines


def test_the_best_plans_are_placed_otherwise_too():
    """psi reaches past the field (its edges are seen at an angle from outside): lanes over that area and from
    edge to edge are candidates of the best spacings, screened, and flown exactly when they are close."""
    m = mission()
    sc = scenario_for(m)
    imp = importance_area(sc.grid, sc.state.psi, sc.flight_box).bounds()
    f, fb = sc.field, sc.flight_box
    assert imp is not None and imp.x0 < f.x0 and imp.x1 > f.x1 and imp.y0 < f.y0 and imp.y1 > f.y1
    assert imp.x0 >= fb.x0 and imp.x1 <= fb.x1 and imp.y0 >= fb.y0 and imp.y1 <= fb.y1
    base = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)[0]
    others = placements(base, sc.field, sc.footprint(), importance_area(sc.grid, sc.state.psi, sc.flight_box),
                        m.fleet.n)
    assert sorted((o.edges, o.area) for o in others) == [(False, "importance"), (True, "field"),
                                                         (True, "importance")]
    choice = sc.plan_flight()
    assert choice is not None
    labels = [r["plan"] for r in choice.candidates]
    placed = [r for r in choice.candidates if "edge to edge" in r["plan"] or "over the importance" in r["plan"]]
    assert 3 <= len(placed) <= 3 * m.plan.exact and len(labels) == len(set(labels))
    assert all("screened_J" in r for r in placed)
    exact = [r for r in choice.candidates if r.get("t_target_s") is not None]
    assert min(r["t_target_s"] for r in exact) == pytest.approx(choice.t_target, abs=0.01)


def test_the_followers_track_is_what_its_commands_fly():
    paths = survey_paths(Box(0, 30, 0, 40), 2, 2.5, "crosshatch")
    start = np.array([[3.0, 0.5], [7.0, 0.5]])
    track, last = PathFollower(paths, 5.0, 0.05).track(start, 3000)
    f = PathFollower(paths, 5.0, 0.05)
    p, flown = start.copy(), []
    for _ in range(3000):
        flown.append(p.copy())
        p = p + f.command(p) * 0.05
    assert np.abs(track - np.array(flown)).max() < 1e-9
    assert f.done() and 0 < last < 3000


def test_crossing_lanes_are_flown_through_the_safety_filter():
    """Two drones whose lanes cross head-on: the QP keeps them d_ca apart; the lanes are still flown."""
    m = mission(fleet={"start": [[2.0, 10.0], [22.0, 10.4]]}, run={"duration": 20.0})
    sc = scenario_for(m)
    sc.controller.plan = None
    follower = PathFollower([np.array([[22.0, 10.0]]), np.array([[2.0, 10.4]])], m.fleet.u_max, m.run.dt)
    tr = Trace()
    step = sc.step()
    step.planner.plan = follower
    from mission.coverage.step import kinematic_ticks
    for rec in kinematic_ticks(step, sc.start, m.run.dt, 400):
        tr.record(rec)
        if follower.done():
            break
    P = np.array(tr.p)
    assert follower.done()
    assert min(min_separation(p) for p in P) >= m.controller.d_ca
    assert np.abs(P[-1] - [[22.0, 10.0], [2.0, 10.4]]).max() < 0.5


@pytest.mark.parametrize("offset", [0.4, 0.05])
def test_head_on_lanes_on_the_vehicles_response_with_a_look_ahead_stay_apart(offset):
    """As a flight flies them: PX4's velocity response (mission.vehicle.response.OffboardResponse) and the bridge's look-ahead.
    The look-ahead positions of two drones closing at 10 m/s pass through each other 3 m before the drones do;
    rows written on them let the drones through (the 3-vehicle demo met at 0.13 m, the 20-vehicle one at
    0.05 m); and the single integrator's barrier brakes later than 3 m/s2 can stop. Written on where the
    drones are, braking for where they are heading and no faster than they can stop, they keep d_ca."""
    from fleet_bridge.autopilots import PX4
    from mission.coverage.step import kinematic_ticks
    from mission.vehicle.response import OffboardResponse

    # the controller a flight on PX4 makes (manager._controller): braking at flight.brake_decel after PX4's
    # velocity loop's run-on
    m = mission(fleet={"start": [[2.0, 10.0], [22.0, 10.0 + offset]]}, run={"duration": 20.0},
                controller={"brake_decel": 3.0, "brake_delay": PX4.stop_run_on_s})
    sc = scenario_for(m)
    follower = PathFollower([np.array([[22.0, 10.0]]), np.array([[2.0, 10.0 + offset]])], m.fleet.u_max, m.run.dt)
    step = sc.step()
    step.planner.plan = follower
    P = []
    for rec in kinematic_ticks(step, sc.start, m.run.dt, 600, dynamics=OffboardResponse(2),
                               lookahead=m.flight.lookahead):
        P.append(rec.p)
        if follower.done():
            break
    assert m.flight.lookahead > 0 and follower.done()
    assert min(min_separation(p) for p in P) >= m.controller.d_ca


@pytest.mark.looptime
async def test_a_planned_flight_flies_its_lanes_on_the_vehicles(tmp_path):
    """Through the in-memory autopilots (their velocity lag, the look-ahead): the plan is announced, flown
    at the speed limit, and the mission reaches the planner's target within a few seconds of the plan.
    Velocity setpoints (the next test: trajectory setpoints)."""
    m = mission()
    await demo(3, tmp_path, "memory", mission=m,
               settings=FlightConfig(end_fraction=0.1, time_limit=150, setpoint="velocity"))
    ev = events(tmp_path)
    plan = next(e for e in ev if e["event"] == "plan")
    assert plan["chosen"] != "aacc" and "coverage_done" in [e["event"] for e in ev]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["plan"] == plan["chosen"] and s["outcome"] == "completed"
    # the in-memory flight is repeatable (next test): 0.977-0.998x the plan over fleet seeds 0-9
    assert s["t_final"] <= 1.05 * plan["t_target_s"]
    _head, a = read_ts(tmp_path)
    V = np.stack([a[:, [5 + 4 * i, 6 + 4 * i]] for i in range(3)], 1)
    speed = np.hypot(V[..., 0], V[..., 1])
    assert np.nanmedian(speed[speed > 0.5]) > 0.75 * m.fleet.u_max       # PX4's slow velocity tail on short lanes
    assert (tmp_path / "plan.json").exists()


@pytest.mark.looptime
async def test_a_planned_flight_with_trajectory_setpoints_flies_as_planned(tmp_path):
    """Trajectory setpoints: planned with the response to them, flown close to the plan, at z_c, never past
    u_max (the reference's lead is cut so that PX4's position loop cannot push the vehicle faster)."""
    m = mission()
    await demo(3, tmp_path, "memory", mission=m,
               settings=FlightConfig(end_fraction=0.1, time_limit=150, setpoint="trajectory"))
    ev = events(tmp_path)
    plan = next(e for e in ev if e["event"] == "plan")
    s = json.loads((tmp_path / "summary.json").read_text())
    # lanes: AACC, ranked by one draw of the position wander, was chosen here at 41.85 s and flew 0.92-1.36x
    # that over fleet seeds 0-9 (46.5 s on average); ranked by its mean over the planner's draws (AACC_DRAWS) it
    # loses to lanes 2 m, predicted at 42.8 s and flown 1.003-1.023x that over the same seeds
    assert plan["chosen"] != "aacc" and s["outcome"] == "completed"
    assert s["t_final"] <= 1.05 * plan["t_target_s"]
    _head, a = read_ts(tmp_path)
    V = np.stack([a[:, [5 + 4 * i, 6 + 4 * i]] for i in range(3)], 1)
    assert np.nanmax(np.hypot(V[..., 0], V[..., 1])) <= m.fleet.u_max + 0.05
    z = a[:, -3:]
    assert np.nanmean(np.abs(z - m.fleet.z_c) <= 1.0) > 0.9


@pytest.mark.looptime
async def test_a_planned_flight_in_the_loops_time_is_repeatable(tmp_path):
    """The in-memory vehicles live in the event loop's time: planning before take-off takes none of it, so that
    the same mission flies the same way twice (computed in a thread, the plan let them stand for however long
    it took, under a virtual clock, and the chaotic AACC flight ended anywhere in 0.96-1.58x its plan)."""
    m = mission()
    runs = []
    for k in range(2):
        await demo(3, tmp_path / str(k), "memory", mission=m,
                   settings=FlightConfig(end_fraction=0.1, time_limit=150, setpoint="trajectory"))
        runs.append((tmp_path / str(k) / "timeseries.csv").read_text())
    assert runs[0].count("\n") > 500 and runs[0] == runs[1]


@pytest.mark.looptime
async def test_a_survey_flown_on_the_vehicles_holds_at_its_end(tmp_path):
    m = mission(plan={"planner": "survey", "spacing": 3.0}, field={"x": [0.0, 12.0], "y": [0.0, 12.0]},
                fleet={"start": [[2.0, 1.0], [6.0, 1.0], [10.0, 1.0]]})
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.001, time_limit=60))
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["plan"] == "survey lanes 3 m"
    _head, a = read_ts(tmp_path)
    V = np.stack([a[:, [5 + 4 * i, 6 + 4 * i]] for i in range(3)], 1)
    assert np.nanmax(np.hypot(V[-20:, :, 0], V[-20:, :, 1])) < 0.2        # hovering at the end, not AACC


@pytest.mark.parametrize("velocity_only, on_lanes", [(True, True), (True, False), (False, True)])
def test_the_compiled_lane_flight_is_the_python_one(velocity_only, on_lanes):
    """The planner's compiled flight of a lane plan (mission.vehicle.response.fly_lanes) against PathFollower and
    OffboardResponse stepped in Python, tick by tick, for every lane plan of the small orchard: velocity
    setpoints inverted as a flight sends them on lanes, as they are (PX4's loop falling short), and trajectory
    setpoints."""
    from mission.plans.planner import flown_track
    from mission.sources import scenario_for
    from mission.vehicle.response import OffboardResponse

    sc = scenario_for(mission())
    m = sc.mission
    plans = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)
    assert len(plans) >= 4
    for lp in plans:           # no wander: the Python stepping has none (tests/test_planning's wander test)
        resp, compiled = (OffboardResponse(m.fleet.n, velocity_only, wander=0.0) for _ in range(2))
        resp.on_lanes = compiled.on_lanes = on_lanes
        fast, last = flown_track(lp, sc.start, m.fleet.u_max, m.run.dt, 900, compiled, 0.3)
        # its bound method is no OffboardResponse: flown_track steps it in Python
        slow, last_py = flown_track(lp, sc.start, m.fleet.u_max, m.run.dt, 900, resp.__call__, 0.3)
        assert last == last_py and fast.shape == slow.shape
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)


def _off_path(track: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Each point's distance to the polyline ``path``."""
    a, b = path[:-1], path[1:]
    d = b - a
    t = np.clip(np.einsum("pkd,kd->pk", track[:, None, :] - a[None], d) / np.maximum((d * d).sum(1), 1e-12), 0, 1)
    near = a[None] + t[..., None] * d[None]
    return np.min(np.hypot(*(track[:, None, :] - near).transpose(2, 0, 1)), axis=1)


class _Stepped:
    """A response stepped in Python (no OffboardResponse: flown_track does not compile it)."""

    def __init__(self, r):
        self.r = r

    def __call__(self, v, u, dt):
        return self.r(v, u, dt)

    def reported(self, p, v, dt):
        return self.r.reported(p, v, dt)


def test_the_compiled_flight_reports_the_wander_the_python_one_does():
    """With PX4 SIH's position wander (a flight's prediction), the compiled lane flight and the Python stepping
    of the same response and wander draw the same errors: the same reported track; and the follower holds
    that reported track on its lanes, as in a flight (it is the true one that wanders)."""
    from mission.plans.planner import flown_track
    from mission.sources import scenario_for
    from mission.vehicle.response import OffboardResponse

    sc = scenario_for(mission())
    m = sc.mission
    lp = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)[0]
    fast, last = flown_track(lp, sc.start, m.fleet.u_max, m.run.dt, 1200, OffboardResponse(m.fleet.n), 0.3)
    slow, last_py = flown_track(lp, sc.start, m.fleet.u_max, m.run.dt, 1200, _Stepped(OffboardResponse(m.fleet.n)),
                                0.3)
    assert last == last_py
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    calm, _ = flown_track(lp, sc.start, m.fleet.u_max, m.run.dt, 1200, OffboardResponse(m.fleet.n, wander=0.0), 0.3)
    assert np.abs(fast[:len(calm)] - calm[:len(fast)]).max() > 0.2       # the wander moves the flight ...
    for i, path in enumerate(lp.paths):          # ... but what it reports stays on its lanes
        off = _off_path(fast[40:, i], path)
        assert np.median(off) < 0.5, (i, np.median(off))     # 0.32-0.39 m; 0.13-0.2 m without the wander


def test_another_wander_seed_is_another_draw_in_the_compiled_flight_and_the_python_one():
    """OffboardResponse(seed=k) (tests/bench/probe.py: many PX4-like flights of one mission) draws other errors,
    and the compiled lane flight draws the same ones as the Python stepping: both take the response's own seed."""
    from mission.plans.planner import flown_track
    from mission.sources import scenario_for
    from mission.vehicle.response import OffboardResponse

    sc = scenario_for(mission())
    m = sc.mission
    lp = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)[0]
    args = (lp, sc.start, m.fleet.u_max, m.run.dt, 600)
    default, _ = flown_track(*args, OffboardResponse(m.fleet.n), 0.3)
    fast, _ = flown_track(*args, OffboardResponse(m.fleet.n, seed=7), 0.3)
    slow, _ = flown_track(*args, _Stepped(OffboardResponse(m.fleet.n, seed=7)), 0.3)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    assert np.abs(fast - default).max() > 0.1


def test_the_planner_predicts_lanes_inverted_and_aacc_as_sent():
    """A flight sends velocity setpoints through PX4's velocity loop inverted while a plan's lanes are flown
    (fleet_bridge.steering), and as they are after them and under AACC: the planner's rollout predicts the
    lanes so (faster than vehicles falling short of them would fly), and AACC as sent (the same as a response
    that never inverts)."""
    from mission.plans.planner import fly_exactly
    from mission.vehicle.response import OffboardResponse

    sc = scenario_for(mission())
    m = sc.mission
    psi, target = sc.state.psi.copy(), 0.3 * sc.state.J0

    def short():           # never inverted; no OffboardResponse, so the rollout does not switch it
        r = OffboardResponse(m.fleet.n)
        r.on_lanes = False
        return _Stepped(r)

    lp = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)[0]
    t_lanes, _ = fly_exactly(sc, lp, psi, 60.0, target, lambda: OffboardResponse(m.fleet.n), 0.3, m.flight)
    t_short, _ = fly_exactly(sc, lp, psi, 60.0, target, short, 0.3, m.flight)
    assert t_lanes is not None and t_short is not None and t_lanes < t_short - 1.0, (t_lanes, t_short)
    aacc = [fly_exactly(sc, None, psi, 20.0, target, f, 0.3, m.flight)[1]
            for f in (lambda: OffboardResponse(m.fleet.n), short)]
    assert aacc[0] == aacc[1], aacc
