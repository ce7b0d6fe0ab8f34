"""Lane plans flown by the autopilots themselves (plan.execution = "mission"), on the in-memory fleet: the upload,
the bridge's watch (separation, pilots, the end of the missions) and the switch to offboard after them."""

import asyncio

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from fleet_bridge import planfile
from fleet_bridge.autopilots import Role
from fleet_bridge.crew import MISSION_END_S, Member
from fleet_bridge.flight import FlyRequest, demo, fly, start_homes
from fleet_bridge.lane_mission import closing_in, lane_items
from fleet_bridge.memory_link import MemoryFleet
from mission.config import FlightConfig
from mission.coverage.metrics import min_separation
from mission.frames import FieldFrame
from mission.plans.planner import Choice
from mission.plans.survey import LanePlan
from mission.sources import scenario_for
from mission.vehicle.px4 import Mode
from mission.vehicle.waypoints import acceptance

from .test_bridge import events, phases, read_sent, read_ts
from .test_planning import mission

# the small orchard stretched to 30 x 50 m: lanes flown as missions beat AACC there (64.3 s to 10 % of J0
# against AACC's 63.3-86.5 s over the planner's draws). At 30 x 40 m AACC's mean over its draws (54.8 s) beat
# them (55.6 s), and at 30 x 30 m AACC beat them by 7 % (43.3 against 46.5 s) once velocity setpoints met PX4's
# velocity loop as fitted (mission.vehicle.response.TAU_VELOCITY, limited by tilt, not MPC_ACC_HOR)
LONG = {"x": [0.0, 30.0], "y": [0.0, 50.0]}


@pytest.mark.looptime
async def test_lanes_flown_as_the_autopilots_missions(tmp_path):
    """plan.execution = "mission" on the in-memory autopilots: each vehicle's lanes are uploaded before it arms
    and flown by its autopilot in mission mode, no setpoint streamed meanwhile; psi follows the positions they
    report; once every mission is flown the fleet goes on in offboard (AACC) to the target (1 % of J0), past
    the lanes of the planner's choice for missions on this field, a crosshatch."""
    m = mission(plan={"planner": "auto", "execution": "mission"}, field=LONG)
    s = await demo(3, tmp_path, "memory", mission=m,
                   settings=FlightConfig(end_fraction=0.01, time_limit=240, setpoint="velocity"))
    ev = events(tmp_path)
    kinds = [e["event"] for e in ev]
    plan = next(e for e in ev if e["event"] == "plan")
    assert plan["chosen"] != "aacc" and s["outcome"] == "completed", s
    up = next(e for e in ev if e["event"] == "mission_upload")
    assert len(up["report"]) == 3 and all(r["ok"] for r in up["report"])
    assert kinds.index("mission_upload") < kinds.index("arming") < kinds.index("mission_start")
    assert "offboard" not in kinds[:kinds.index("mission_start")]
    lanes = next(e for e in ev if e["event"] == "lanes_flown")
    assert sorted(lanes["vehicles"]) == [1, 2, 3] and "coverage_done" in kinds
    assert not [e for e in ev if e["event"] in ("pilot_takeover", "autopilot_failsafe", "vehicle_out")]
    # J fell while the autopilots flew: the lanes covered most of the field before the offboard part
    _head, a = read_ts(tmp_path)
    t_lanes = lanes["t"]
    J = a[:, 1] / a[0, 1]
    assert J[np.searchsorted(a[:, 0], t_lanes)] < 0.35
    # controller.csv records no velocity sent while the autopilots fly their missions, and the offboard ones after
    t_sent, u = read_sent(tmp_path)
    flying = t_sent < t_lanes - 1.0
    assert flying.sum() > 100 and np.all(np.isnan(u[flying]))
    assert np.all(np.isfinite(u[t_sent > t_lanes + 1.0]))
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
    assert min(min_separation(p) for p in P) >= m.controller.d_ca



async def _fly_paths(tmp_path, paths: list[np.ndarray], seconds: float, faults: dict | None = None,
                     execution: str = "mission", **flight) -> dict:
    """The small orchard flown with these lanes as a plan file, each vehicle's as its mission (or in offboard);
    ``flight``: settings other than the default."""
    m = mission(plan={"planner": "auto", "execution": execution})
    settings = FlightConfig(end_fraction=0.0, time_limit=seconds, setpoint="velocity", **flight)
    planfile.write(tmp_path / "plan.json", Choice("crafted", LanePlan("lanes", 2.5, paths, "hold"), None, [], 0.0),
                   scenario_for(m), settings)
    async with MemoryFleet(homes=start_homes(m)) as mem:
        for k, fs in (faults or {}).items():
            for name, value in fs.items():
                setattr(mem.vehicles[k].faults, name, value)
        return await fly(FlyRequest(m, [], tmp_path / "run", "memory", settings=settings,
                                    plan_file=tmp_path / "plan.json", accept_risk=True), links=list(mem.links()))


def test_a_lane_after_a_hop_starts_at_a_wider_acceptance_radius():
    """PX4 runs on past a lane's end and misses the 1 m radius of the hop's end by centimetres, then wanders
    for seconds: the waypoint that ends a hop and starts a lane takes 1.5 m, lane ends and the first and last
    waypoints 1 m."""
    way = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 2.5], [0.0, 2.5], [0.0, 5.0], [40.0, 5.0]])
    items = lane_items(way, FieldFrame((44.59, 7.49, 0.0), 0.0), 10.0, 5.0)
    radii = [it.params[1] for it in items if it.command == mav.MAV_CMD_NAV_WAYPOINT]
    assert radii == [1.0, 1.0, 1.5, 1.0, 1.5, 1.0]
    # a crosshatch's long turn legs are lanes too: no wider radius where no hop ends
    cross = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]])
    assert acceptance(cross).tolist() == [1.0, 1.0, 1.0, 1.0]


def test_the_watch_tells_a_pair_setting_off_in_line_from_one_closing_in():
    """The watch's rule on states PX4 SIH reported: vehicles 2 and 3 of the orchard 1.5-2 s into their missions,
    in line for their first waypoints, the one behind a little faster for a moment (2.47 m apart and 0.4 m/s
    faster in one flight, 1.68 m and 0.12 m/s in another), are left on their missions; the same pair closing
    at 2 m/s, and two head-on at 5 m/s each 16 m apart, are taken into offboard. need = d_ca + margin (1 m),
    braking at 3 m/s2."""
    p, v = np.array([8.886, 0.433]), np.array([2.40, -0.19])
    q, w = np.array([11.347, 0.567]), np.array([2.02, -0.08])
    assert not closing_in(p, v, q, w, 1.0, 3.0)
    assert not closing_in(np.array([10.450, 0.522]), np.array([2.94, -0.42]), np.array([12.125, 0.811]),
                          np.array([2.82, -0.35]), 1.0, 3.0)
    assert closing_in(p, v, q, w - [1.6, 0.0], 1.0, 3.0)
    assert closing_in(np.array([0.0, 0.0]), np.array([5.0, 0.0]), np.array([16.0, 0.3]), np.array([-5.0, 0.0]),
                      1.0, 3.0)
    assert not closing_in(q, w, p, v - [0.5, 0.0], 1.0, 3.0)          # the one behind slower: parting


@pytest.mark.looptime
async def test_two_missions_head_on_go_on_in_offboard_round_each_other(tmp_path):
    """Vehicles 1 and 2 fly the same line towards each other (vehicle 2 turns round at its far end into it): as
    soon as braking from then would bring them within d_ca + margin + 0.25 m, both go on in offboard, where the
    safety filter flies them round each other. Nobody comes within d_ca, nobody is lost or handed over; vehicle 3 flies its own mission to its end."""
    paths = [np.array([[4.0, 12.0], [26.0, 12.0]]), np.array([[26.0, 12.0], [4.0, 12.0]]),
             np.array([[26.0, 2.0], [26.0, 8.0]])]
    s = await _fly_paths(tmp_path, paths, 40.0)
    ev = events(tmp_path / "run")
    took = [e for e in ev if e["event"] == "separation_offboard"]
    assert [sorted(e["vehicles"]) for e in took] == [[1, 2]] and took[0]["distance"] > 2.0, took
    assert not [e for e in ev if e["event"] in ("autopilot_failsafe", "pilot_takeover", "vehicle_out")]
    assert sorted(next(e for e in ev if e["event"] == "lanes_flown")["vehicles"]) == [3]
    _, a = read_ts(tmp_path / "run")
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
    assert min(min_separation(p) for p in P) >= 0.5          # d_ca (0.73 m measured: head-on at 5 m/s each)
    assert s["outcome"] == "completed"


@pytest.mark.looptime
async def test_a_pilot_takes_a_vehicle_flying_its_mission(tmp_path):
    """A pilot switches vehicle 2 to Position while it flies its mission: it is theirs at once (never commanded
    again); the others fly their missions to their end and go on in offboard."""
    paths = [np.array([[2.0, 4.0], [2.0, 26.0]]), np.array([[12.0, 4.0], [12.0, 26.0]]),
             np.array([[22.0, 4.0], [22.0, 26.0]])]
    s = await _fly_paths(tmp_path, paths, 40.0, {1: {"rc_takeover_at": 25.0}})
    ev = events(tmp_path / "run")
    take = [e for e in ev if e["event"] == "pilot_takeover"]
    assert [e["vehicle"] for e in take] == [2] and take[0]["mode"] == "POSCTL"
    assert phases(tmp_path / "run", 2)[-2:] == ["in_coverage", "pilot"]
    lanes = next(e for e in ev if e["event"] == "lanes_flown")
    assert sorted(lanes["vehicles"]) == [1, 3] and lanes["t"] > take[0]["t"]
    assert s["outcome"] == "completed"


@pytest.mark.looptime
async def test_lanes_flown_as_missions_are_predicted_with_the_autopilots_trajectory(tmp_path):
    """The planner flies a mission-executed lane plan as PX4 flies its waypoints (mission.vehicle.waypoints, the
    emulated autopilots' own trajectory), then AACC: the prediction is within 5 % of the flight's time to 10 %
    of J0. (On the 30 x 30 m field, predicted as an offboard flight, it said 40.4 s; the missions took 48.4 s.)"""
    m = mission(plan={"planner": "auto", "execution": "mission"}, field=LONG)
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.1, time_limit=150))
    plan = next(e for e in events(tmp_path) if e["event"] == "plan")
    _head, a = read_ts(tmp_path)
    hit = np.flatnonzero(a[:, 1] <= 0.1 * a[0, 1])
    assert plan["chosen"] != "aacc" and hit.size, plan
    flown = a[hit[0], 0]
    assert abs(plan["t_target_s"] - flown) <= 0.05 * flown, (plan["chosen"], plan["t_target_s"], flown)


@pytest.mark.looptime
async def test_a_vehicle_carried_past_the_box_at_its_lanes_end_is_steered_back(tmp_path):
    """Velocity setpoints, offboard: vehicle 2's lanes end at the field's edge at 5 m/s, heading out, while
    vehicle 1 flies on (to 45 s); then all hold (a survey's end). PX4's velocity loop (as emulated: its
    integral winds down over 15 s) carries vehicle 2 on past its end with 0 commanded; the box rows steer it
    back once it is out of the flight box, where a look-ahead held on the box's edge let it creep on to the
    geofence (PX4 SIH, the orchard: 10 m out), as the hold did after the plan."""
    lanes = [[[x, 4.0], [x, 28.0], [x + 1.0, 28.0], [x + 1.0, 4.0]] for x in (2.0, 4.0, 6.0, 8.0)]
    paths = [np.array(lanes).reshape(-1, 2)[:-1], np.array([[12.0, 28.0], [12.0, 0.0]]),
             np.array([[24.0, 4.0], [24.0, 28.0], [26.0, 28.0], [26.0, 4.0]])]
    _assert_carried_out_and_back(tmp_path, await _fly_paths(tmp_path, paths, 70.0, execution="offboard"))


def _assert_carried_out_and_back(tmp_path, s: dict) -> None:
    """Vehicle 2 went on past its last waypoint (the field's edge, y = 0), at most a metre out of the flight
    box, not on to the geofence, and ended back on the box's edge, held there."""
    box = scenario_for(mission()).flight_box
    _, a = read_ts(tmp_path / "run")
    y2 = a[:, 4 + 4]
    assert y2.min() < 0.0 and y2.min() > box.y0 - 1.0, y2.min()
    assert y2[-1] > box.y0 - 0.1, y2[-1]
    assert s["outcome"] == "completed"


# a survey's end: vehicle 2's last lane ends at the field's edge at 5 m/s, heading out; the others hover
SURVEY_END = [np.array([[4.0, 8.0]]), np.array([[12.0, 28.0], [12.0, 0.0]]), np.array([[20.0, 8.0]])]


@pytest.mark.looptime
async def test_a_surveys_hold_keeps_a_vehicle_carried_on_past_its_end_in_the_box(tmp_path):
    """Velocity setpoints, offboard: the survey's lanes end (vehicle 2's last, at the field's edge at 5 m/s,
    heading out) and the fleet holds. The hold goes through the safety filter as the plan did: vehicle 2,
    carried on by PX4's velocity loop with 0 commanded, is steered back at the flight box's edge (a hold of 0
    for every vehicle, unfiltered, let it run on over 2 m out of the box in 40 s)."""
    _assert_carried_out_and_back(tmp_path, await _fly_paths(tmp_path, SURVEY_END, 40.0, execution="offboard"))


@pytest.mark.looptime
async def test_a_surveys_hold_through_px4s_velocity_loop_inverted_stops_a_vehicle_in_its_braking(tmp_path):
    """The survey's end of the test above with flight.velocity_correction: the hold is sent through PX4's
    velocity loop inverted, the integral its lane wound up taken off: vehicle 2 stops 2.8 m past its lane's end
    (braking from the follower's speed there), where without it ran on 5.2 m, to the flight box's edge."""
    runs = {}
    for corrected in (False, True):
        out = tmp_path / str(corrected)
        out.mkdir()
        s = await _fly_paths(out, SURVEY_END, 40.0, execution="offboard", velocity_correction=corrected)
        assert s["outcome"] == "completed"
        _, a = read_ts(out / "run")
        runs[corrected] = a[:, 4 + 4]
    stopped, ran_on = runs[True].min(), runs[False].min()
    assert stopped > -3.5 and ran_on < stopped - 2.0, (ran_on, stopped)


@pytest.mark.looptime
async def test_a_missions_hold_heard_before_its_last_item_is_its_end():
    """PX4 sends MISSION_ITEM_REACHED once, its heartbeat at 1 Hz and MISSION_CURRENT on its own: the Hold a
    mission ends in may be heard before the last item is reported, or with the report lost. Such a Hold is
    still the mission for MISSION_END_S, in which MISSION_CURRENT says the mission is complete; a Hold that
    stays short of the end is not the mission's (a pilot's, or a failsafe's)."""
    async with MemoryFleet(homes=[(44.5905605, 7.4917301, 0.0)]) as mem:
        mb = Member(0, mem.links()[0], flies=Role.MISSION, mission_count=5)
        st = mb.st

        def heartbeat(mode: Mode) -> None:
            armed = mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            mb.link.receive("HEARTBEAT", {"autopilot": mav.MAV_AUTOPILOT_PX4, "base_mode": armed,
                                          "custom_mode": mode.custom_mode, "type": mav.MAV_TYPE_HEXAROTOR})

        heartbeat(Mode.MISSION)
        mb.link.receive("MISSION_ITEM_REACHED", {"seq": 3})
        assert st.in_role(Role.MISSION) and mb.covering() and not mb.mission_done()
        heartbeat(Mode.HOLD)              # the mission's end heard first ...
        assert mb.covering()
        await asyncio.sleep(0.8 * MISSION_END_S)
        mb.link.receive("MISSION_CURRENT", {"seq": 4, "total": 5, "mission_state": mav.MISSION_STATE_COMPLETE})
        await asyncio.sleep(MISSION_END_S)
        assert mb.mission_done() and mb.covering()           # ... then said, by MISSION_CURRENT
        # a Hold mid-mission: its mission for MISSION_END_S, then not
        mb = Member(0, mem.links()[0], flies=Role.MISSION, mission_count=5)
        mb.link.receive("MISSION_CURRENT", {"seq": 2, "total": 5, "mission_state": mav.MISSION_STATE_ACTIVE})
        heartbeat(Mode.MISSION)
        mb.link.receive("MISSION_ITEM_REACHED", {"seq": 1})
        heartbeat(Mode.HOLD)
        assert mb.covering()
        await asyncio.sleep(0.5 * MISSION_END_S)
        assert mb.covering()
        await asyncio.sleep(0.6 * MISSION_END_S)
        assert not mb.covering() and not mb.mission_done()
