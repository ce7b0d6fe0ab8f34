"""The mission manager's logic on in-memory vehicles, in the event loop's virtual time (looptime).

No sockets and no real waiting: a minute of flight takes about a second, and
the same mission flown twice gives the same run byte for byte. The real
backends over UDP are covered by test_bridge.py.
"""
import json
import math
import time

import looptime
import numpy as np
import pytest

from fleet_bridge.flight import demo
from fleet_bridge.link import LinkError
from fleet_bridge.manager import PreflightError
from fleet_bridge.memory_link import PHYSICS_HZ
from mission.config import FlightConfig, load_mission
from mission.coverage.metrics import min_separation
from mission.frames import FieldFrame
from mission.vehicle.px4 import Mode

from .test_bridge import SMALL, events, phases, read_sent, read_ts

pytestmark = pytest.mark.looptime


def small_mission(**flight):
    return load_mission(preset="ifac2022", overrides={**SMALL, "flight": flight} if flight else SMALL)


async def test_mission_flies_lands_and_keeps_its_guarantees(tmp_path):
    m = small_mission()
    fleets = []
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=120),
               on_fleet=fleets.append)
    every = [e["event"] for e in events(tmp_path)]
    kinds = [k for k in every if k not in ("phase", "camera_virtual", "camera_start")]
    # braking: the filter takes the emulated PX4's MPC_ACC_HOR and its velocity loop's run-on, before the fence
    assert kinds[:8] == ["start", "preflight", "braking", "fence", "arming", "takeoff", "at_altitude", "offboard"]
    # the cameras start while offboard is entered, and before the coverage
    cams = [i for i, k in enumerate(every) if k.startswith("camera_")]
    assert cams and max(cams) < every.index("coverage_start") and min(cams) > every.index("at_altitude")
    assert "coverage_done" in kinds and kinds[-2:] == ["landed", "end"]
    for sysid in (1, 2, 3):       # every vehicle through the whole lifecycle, in order
        assert phases(tmp_path, sysid) == ["ready", "armed", "taking_off", "at_altitude", "in_coverage", "ending",
                                           "landing", "landed"]
    _head, a = read_ts(tmp_path)
    assert a[-1, 1] <= 0.3 * a[0, 1]
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
    V = np.stack([a[:, [5 + 4 * i, 6 + 4 * i]] for i in range(3)], 1)
    assert np.nanmax(np.hypot(V[..., 0], V[..., 1])) <= m.fleet.u_max + 0.05
    assert min(min_separation(p) for p in P) >= m.controller.d_ca
    assert np.nanmax(np.abs(a[:, -3:] - m.fleet.z_c)) < 1.0
    # the velocities sent are recorded beside what the vehicles flew: within u_max, and each vehicle's followed
    # by its own flight half a second on (the emulated PX4's velocity loop lags; 0.73-0.84 per axis)
    t_sent, u = read_sent(tmp_path)
    assert np.array_equal(t_sent, a[:, 0]) and np.all(np.isfinite(u))
    assert np.hypot(u[..., 0], u[..., 1]).max() <= m.fleet.u_max + 1e-6
    lag = int(round(0.5 / m.run.dt))
    for i in range(3):
        for k in range(2):
            assert np.corrcoef(u[:-lag, i, k], V[lag:, i, k])[0, 1] > 0.6, (i, k)
    for v in fleets[0].vehicles:
        assert v.model.landed and not v.model.armed
        assert v.model.stats.max_gap_offboard <= 0.11          # 20 Hz stream, no gap in virtual time
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] is True and s["outcome"] == "completed" and (tmp_path / "psi" / "index.csv").exists()


@pytest.mark.looptime(False)
def test_the_same_mission_twice_gives_the_same_run(tmp_path):
    m = small_mission()
    for name in ("a", "b"):       # each in a fresh virtual-time loop starting at t = 0
        loop = looptime.new_event_loop(start=0.0)
        try:
            loop.run_until_complete(demo(3, tmp_path / name, "memory", mission=m,
                                         settings=FlightConfig(end_fraction=0.6, time_limit=60)))
        finally:
            loop.close()
    assert (tmp_path / "a" / "timeseries.csv").read_text() == (tmp_path / "b" / "timeseries.csv").read_text()


async def test_flight_table_of_the_mission_file_is_used(tmp_path):
    m = small_mission(time_limit=6.0, end_fraction=0.0)
    await demo(3, tmp_path, "memory", mission=m)
    ev = events(tmp_path)
    limit = next(e for e in ev if e["event"] == "time_limit")
    assert 6.0 <= limit["t"] <= 6.2
    assert "flight" in (tmp_path / "mission.toml").read_text()


@pytest.mark.looptime
async def test_silent_vehicle_leaves_and_the_others_finish(tmp_path):
    m = small_mission()
    fleets = []

    def arm_fault(fleet):
        fleets.append(fleet)
        fleet.vehicles[2].faults.silent_at = 20.0      # a few seconds into the coverage (take-off ends ~13 s)

    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.15, time_limit=200),
               on_fleet=arm_fault)
    ev = events(tmp_path)
    out = [e for e in ev if e["event"] == "vehicle_out"]
    assert len(out) == 1 and out[0]["vehicle"] == 3 and "silent" in out[0]["reason"]
    assert out[0]["t"] is not None
    assert "coverage_done" in [e["event"] for e in ev]
    _, a = read_ts(tmp_path)
    assert np.isnan(a[-1, 3 + 4 * 2])                 # drone 3 is out of the partition
    for v in fleets[0].vehicles[:2]:
        assert v.model.landed and not v.model.armed
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["outcome"] == "vehicles_lost" and s["completed"] is False     # a loss is not a success


async def test_controller_fault_sends_zero_velocity_and_holds(tmp_path):
    m = small_mission()
    fleets = []

    def arm(mgr):
        """The controller raises from mission time 8 s on, as a bug in it would."""
        real = mgr._controller

        def controller(alive):
            c = real(alive)
            if mgr._event_time() is not None and mgr._event_time() >= 8.0:
                raise RuntimeError("injected controller fault")
            return c
        mgr._controller = controller

    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.01, time_limit=120),
               on_fleet=fleets.append, on_manager=arm)
    ev = events(tmp_path)
    fault = next(e for e in ev if e["event"] == "controller_fault")
    hold = next(e for e in ev if e["event"] == "hold")
    assert "injected" in fault["error"] and "controller fault" in hold["reason"]
    start = next(e for e in ev if e["event"] == "coverage_start")["vehicle_time"]
    t_fault = start + fault["t"]                       # vehicle time of the fault (ms resolution)
    for v in fleets[0].vehicles:
        after = [r for r in v.model.stats.recent if r[0] >= t_fault - 1e-9 and not math.isnan(r[1])]
        assert after, "no setpoint after the fault"
        # the zero setpoint goes out at once (a stream setpoint of the same physics step may predate it)
        zero = [r for r in after if math.hypot(r[1], r[2]) < 1e-6]
        assert zero and zero[0][0] <= t_fault + 1 / PHYSICS_HZ + 0.001
        assert all(math.hypot(r[1], r[2]) < 1e-6 for r in after if r[0] > zero[0][0])
        assert np.allclose(v.model.setpoint.vel, 0.0)    # what the vehicle holds when it is told to land
        assert v.model.landed and not v.model.armed
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["outcome"] == "incomplete" and s["cut_short"] == "controller fault", s


async def test_a_tick_over_its_compute_budget_stops_the_fleet_and_lands_it(tmp_path):
    """One tick whose compute takes longer than flight.tick_budget (a stalled solver, a machine swapping): its
    velocities would be stale when sent, so zero velocity goes out at once, the coverage ends and the fleet
    lands. Real time, as the budget is: a sleep in the controller stalls the loop without moving its clock."""
    m = small_mission()
    fleets, slow = [], []

    def arm(mgr):
        real = mgr._controller

        def controller(alive):
            if not slow and mgr._event_time() is not None and mgr._event_time() >= 8.0:
                slow.append(mgr._event_time())
                time.sleep(1.5 * mgr.s.tick_budget)
            return real(alive)
        mgr._controller = controller

    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.01, time_limit=120),
                   on_fleet=fleets.append, on_manager=arm)
    ev = events(tmp_path)
    over = [e for e in ev if e["event"] == "tick_overrun"]
    assert len(slow) == 1 and len(over) == 1 and over[0]["compute_s"] >= 1.5 * 0.25
    assert next(e for e in ev if e["event"] == "hold")["reason"] == "tick overrun"
    start = next(e for e in ev if e["event"] == "coverage_start")["vehicle_time"]
    for v in fleets[0].vehicles:
        after = [r for r in v.model.stats.recent if r[0] >= start + over[0]["t"] - 1e-9 and not math.isnan(r[1])]
        assert after and math.hypot(after[0][1], after[0][2]) < 1e-6     # the stale velocities were never sent
        assert v.model.landed and not v.model.armed
    # cut short at 8 s of coverage and landed: incomplete, not completed (it said completed before)
    assert s["outcome"] == "incomplete" and not s["completed"] and s["cut_short"] == "tick overrun", s


async def test_preflight_refusals_arm_nobody(tmp_path):
    m = small_mission()
    fleets = []
    with pytest.raises(PreflightError, match="duplicated: \\[2\\]"):
        await demo(3, tmp_path / "dup", "memory", mission=m, fleet_options={"sysids": [1, 2, 2]},
                   on_fleet=fleets.append)
    assert not any(v.model.armed for v in fleets[0].vehicles)
    assert (tmp_path / "dup" / "summary.json").exists()
    fleets = []

    def no_gps(fleet):
        fleets.append(fleet)
        fleet.vehicles[1].faults.gps_loss_at = 0.0

    with pytest.raises(PreflightError, match="vehicle 2 GPS"):
        await demo(3, tmp_path / "gps", "memory", mission=m, on_fleet=no_gps)
    assert not any(v.model.armed for v in fleets[0].vehicles)
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    homes = [tuple(float(v) for v in frame.to_geodetic(x, 2.0, 0.0)) for x in (4.0, 4.3, 12.0)]
    fleets = []
    with pytest.raises(PreflightError, match="start separation"):
        await demo(3, tmp_path / "close", "memory", mission=m, fleet_options={"homes": homes},
                   on_fleet=fleets.append)
    assert not any(v.model.armed for v in fleets[0].vehicles)


async def test_low_battery_sends_that_vehicle_home(tmp_path):
    m = small_mission()
    fleets = []

    def low(fleet):
        fleets.append(fleet)
        fleet.vehicles[0].faults.low_battery_at = 12.0

    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=100),
               on_fleet=low)
    out = next(e for e in events(tmp_path) if e["event"] == "vehicle_out")
    assert out["vehicle"] == 1 and "low battery" in out["reason"]
    v = fleets[0].vehicles[0].model
    assert any(what.startswith("mode RTL") for _, what in v.events)
    assert v.landed and not v.armed and np.hypot(*v.pos[:2]) < 1.0      # back at its home
    assert json.loads((tmp_path / "summary.json").read_text())["outcome"] == "completed"   # sent home as asked


async def test_rc_takeover_leaves_that_vehicle_with_the_pilot(tmp_path):
    m = small_mission()
    fleets = []

    def takeover(fleet):
        fleets.append(fleet)
        fleet.vehicles[1].faults.rc_takeover_at = 20.0          # mid-coverage (take-off ends about 13 s)

    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.2, time_limit=60),
                   on_fleet=takeover)
    ev = events(tmp_path)
    take = [e for e in ev if e["event"] == "pilot_takeover"]
    assert len(take) == 1 and take[0]["vehicle"] == 2 and take[0]["mode"] == "POSCTL" and not take[0]["bridge_stall"]
    assert "offboard" not in [e["event"] for e in ev[ev.index(take[0]):]]   # never asked back into offboard
    v = fleets[0].vehicles[1].model
    t_switch = next(t for t, what in v.events if "RC takeover" in what)
    assert v.stats.last_t <= t_switch + 0.3                      # no setpoint after the switch (and its report)
    assert v.mode.name == "POSCTL" and v.armed and not v.landed   # still with the pilot, in the air
    assert not any(w.startswith(("mode LAND", "mode RTL")) for t, w in v.events if t > t_switch)
    for other in (fleets[0].vehicles[0], fleets[0].vehicles[2]):
        assert other.model.landed and not other.model.armed
    assert "coverage_done" in [e["event"] for e in ev] and s["outcome"] == "completed"


async def test_a_mode_switch_from_elsewhere_is_not_fought(tmp_path):
    """A ground station switches vehicle 2 to HOLD: the bridge hands it over instead of re-entering offboard."""
    m = small_mission()
    fleets = []
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.2, time_limit=60),
               on_fleet=fleets.append, on_manager=lambda mgr: _switch_to_hold(fleets))
    ev = events(tmp_path)
    fs = [e for e in ev if e["event"] == "autopilot_failsafe"]
    assert len(fs) == 1 and fs[0]["vehicle"] == 2 and fs[0]["mode"] == "HOLD"
    v = fleets[0].vehicles[1].model
    assert v.mode.name == "HOLD" and not v.landed                # left where the operator put it
    assert "coverage_done" in [e["event"] for e in ev]


def once_in_offboard(fleets, index: int, after_s: float, act) -> None:
    """Call act(model) on vehicle ``index`` of the (first) fleet after_s seconds after it entered OFFBOARD."""
    import asyncio

    async def later():
        v = fleets[0].vehicles[index].model
        while v.mode is not Mode.OFFBOARD:
            await asyncio.sleep(0.1)
        await asyncio.sleep(after_s)
        act(v)
    asyncio.get_running_loop().create_task(later())


def _switch_to_hold(fleets):
    once_in_offboard(fleets, 1, 4.0, lambda v: v.request_mode(Mode.HOLD))


async def test_lossy_link_still_completes(tmp_path):
    m = small_mission()
    fleets = []
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.5, time_limit=120),
               fleet_options={"loss": 0.2, "latency": 0.1}, on_fleet=fleets.append)
    assert "coverage_done" in [e["event"] for e in events(tmp_path)]
    assert all(v.dropped_in > 0 for v in fleets[0].vehicles)
    assert all(v.model.landed and not v.model.armed for v in fleets[0].vehicles)


async def test_a_fleet_that_never_armed_is_not_called_completed(tmp_path):
    m = small_mission()

    def refuse(mgr):          # the gate passes, then every autopilot refuses the ARM command itself
        async def denied():
            raise LinkError("arm refused: MAV_RESULT_DENIED")
        for mb in mgr.fleet:
            mb.link.arm = denied
    s = await demo(3, tmp_path, "memory", mission=m, on_manager=refuse)
    assert s["completed"] is False and s["outcome"] == "incomplete"
    outs = [e for e in events(tmp_path) if e["event"] == "vehicle_out"]
    assert len(outs) == 3 and all("arm" in e["reason"] for e in outs)


async def test_a_silent_vehicle_stays_an_obstacle_with_a_growing_clearance(tmp_path):
    """Vehicle 3 goes silent mid-coverage: the others keep away from where it was last seen, by d_ca plus the
    margin at first and by more as the drift it may have had grows (0.5 m/s, up to 10 m)."""
    m = small_mission()

    def arm_fault(fleet):
        fleet.vehicles[2].faults.silent_at = 25.0

    s = FlightConfig(end_fraction=0.0, time_limit=110)
    await demo(3, tmp_path, "memory", mission=m, settings=s, on_fleet=arm_fault)
    _, a = read_ts(tmp_path)
    x3 = a[:, 3 + 4 * 2]
    last = int(np.flatnonzero(np.isfinite(x3))[-1])
    seen = a[last, [3 + 4 * 2, 4 + 4 * 2]]
    t_seen = a[last, 0]
    base = m.controller.d_ca + s.collision_margin
    closest = np.inf
    for row in a[last + 1:]:
        clearance = min(base + s.obstacle_drift * (row[0] - t_seen), s.obstacle_radius_max)
        for i in (0, 1):
            d = math.hypot(row[3 + 4 * i] - seen[0], row[4 + 4 * i] - seen[1])
            closest = min(closest, d - clearance)
            # never within d_ca + margin; the growing clearance kept up to the vehicles' velocity lag (PX4-like
            # response: 1.3 s to stop from 0.9 m/s). Dips at the 10 m boundary: 0.75-1.13 m from flight to
            # flight. A gentler obstacle row (gain 0.5) halves them (0.57 m) but stalls the coverage that
            # skims the clearance (test_silent_vehicle_leaves_and_the_others_finish: J 17.9 % from 90 s on)
            assert d >= base and d >= clearance - 1.2, (row[0], i, d, clearance)
    assert closest < 1.0                      # they did come to the boundary: the rows were active


async def test_an_autopilot_not_ready_yet_is_asked_again_and_every_vehicle_covers(tmp_path):
    """Vehicle 2 answers ARM with TEMPORARILY_REJECTED twice, vehicle 3 accepts OFFBOARD and stays in HOLD the
    first time (both seen on PX4 SITL): the bridge asks again with backoff, and all three enter coverage."""
    m = small_mission()

    def not_ready(fleet):
        fleet.vehicles[1].model.not_ready["arm"] = 2
        fleet.vehicles[2].model.not_ready["offboard"] = 1
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=60),
                   on_fleet=not_ready)
    ev = events(tmp_path)
    assert s["outcome"] == "completed" and "vehicle_out" not in [e["event"] for e in ev]
    retries = [e for e in ev if e["event"] == "retry"]
    arm = [e for e in retries if e["step"] == "arm"]
    assert [e["vehicle"] for e in arm] == [2, 2] and "temporarily rejected" in arm[0]["error"]
    assert [(e["vehicle"], e["step"]) for e in retries if e["step"] == "offboard"] == [(3, "offboard")]
    done = [e for e in ev if e["event"] == "step_done"]
    assert {"vehicle": 2, "step": "arm", "tries": 3}.items() <= done[0].items()


async def test_a_vehicle_that_never_enters_offboard_is_given_up_after_three_requests(tmp_path):
    m = small_mission()
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=60),
                   on_fleet=lambda fleet: fleet.vehicles[0].model.not_ready.update(offboard=99))
    ev = events(tmp_path)
    out = [e for e in ev if e["event"] == "vehicle_out"]
    assert len(out) == 1 and out[0]["vehicle"] == 1 and "3 requests" in out[0]["reason"]
    assert len([e for e in ev if e["event"] == "retry" and e["vehicle"] == 1]) == 2
    assert s["outcome"] == "incomplete"


async def fly_with_faults(tmp_path, faults: dict[int, dict], end_fraction: float = 0.3, time_limit: float = 60):
    """The small mission on the in-memory fleet, ``faults`` ({vehicle index: {Faults field: value}}) set before
    it starts; the summary and the fleet."""
    fleets = []

    def arm(fleet):
        fleets.append(fleet)
        for k, fs in faults.items():
            for name, value in fs.items():
                setattr(fleet.vehicles[k].faults, name, value)
    s = await demo(3, tmp_path, "memory", mission=small_mission(), on_fleet=arm,
                   settings=FlightConfig(end_fraction=end_fraction, time_limit=time_limit))
    return s, fleets[0]


async def test_a_link_that_fades_out_for_3_s_leaves_the_vehicle_to_its_failsafe(tmp_path):
    """Vehicle 2's link drops both ways for 3 s mid-coverage: it is lost after silent_after, its autopilot's
    offboard-loss failsafe takes it (RTL, no RC), and when it reports again it is that failsafe's, never the
    bridge's again; the others finish and the run is not called lost. 3.05 s: positions come back 0.95 s before
    the next heartbeat, so a mode read off the last heartbeat before the silence (OFFBOARD) would be wrong."""
    s, fleet = await fly_with_faults(tmp_path, {1: {"silent_at": 20.0, "silent_for": 3.05}}, 0.0, 40)
    ev = events(tmp_path)
    back = [e for e in ev if e["event"] == "vehicle_back"]
    assert len(back) == 1 and back[0]["vehicle"] == 2 and back[0]["mode"] == "RTL" and back[0]["armed"]
    assert phases(tmp_path, 2)[-3:] == ["in_coverage", "lost", "failsafe"]
    assert 2 not in next(e for e in ev if e["event"] == "ending")["vehicles"]
    v = fleet.vehicles[1].model
    assert v.mode is Mode.RTL or (v.landed and not v.armed)        # its failsafe flew it home, not the bridge
    assert s["outcome"] == "completed"


async def test_a_gps_lost_in_coverage_lands_that_vehicle_as_px4_would(tmp_path):
    """Vehicle 1's GPS fails mid-coverage. PX4 dead-reckons on (positions keep coming) and lands it by itself
    5.5 s later; the bridge does not fly on those positions: it takes the vehicle out and lands it at once."""
    s, fleet = await fly_with_faults(tmp_path, {0: {"gps_loss_at": 20.0}}, 0.0, 40)
    ev = events(tmp_path)
    out = [e for e in ev if e["event"] == "vehicle_out"]
    assert len(out) == 1 and out[0]["vehicle"] == 1 and "GPS lost" in out[0]["reason"]
    assert phases(tmp_path, 1)[-3:] == ["in_coverage", "out", "landed"]
    assert all(w.model.landed and not w.model.armed for w in fleet.vehicles)
    assert s["outcome"] == "completed"


async def test_a_pilot_who_takes_a_climbing_vehicle_keeps_it(tmp_path):
    """The RC switch to Position comes while vehicle 1 climbs: it is the pilot's at once
    (pilot_takeover, not "did not reach z_c"), never commanded again (still armed and airborne in Position at
    the end), and the other two fly the mission."""
    m = small_mission()
    s, fleet = await fly_with_faults(tmp_path, {0: {"rc_takeover_at": 10.0}})
    ev = events(tmp_path)
    take = [e for e in ev if e["event"] == "pilot_takeover"]
    assert len(take) == 1 and take[0]["vehicle"] == 1 and take[0]["mode"] == "POSCTL"
    kinds = [e["event"] for e in ev]
    assert kinds.index("pilot_takeover") < kinds.index("at_altitude")
    assert not any("did not reach" in e.get("reason", "") for e in ev)
    assert 1 not in next(e for e in ev if e["event"] == "ending")["vehicles"]
    v = fleet.vehicles[0].model
    assert v.armed and not v.landed and v.mode is Mode.POSCTL and 0.5 < v.altitude < m.fleet.z_c - 1.0
    assert s["outcome"] == "completed" and "coverage_done" in kinds
    assert s["vehicles"]["1"] == {"phase": "pilot", "why": "handed over: pilot_takeover (POSCTL)"}
    assert s["vehicles"]["2"]["phase"] == s["vehicles"]["3"]["phase"] == "landed"
    assert phases(tmp_path, 1) == ["ready", "armed", "taking_off", "pilot"]


async def test_a_pilot_who_takes_a_landing_vehicle_keeps_it(tmp_path):
    """The switch comes after the bridge told everyone to land: that vehicle is the pilot's (no wait for it to
    disarm, no second command), the others land, and the run is not called incomplete for it."""
    m = small_mission()
    fleets = []

    def hook(mgr):
        said = mgr.crew.event

        def event(kind, **f):
            said(kind, **f)
            if kind == "ending":
                v = fleets[0].vehicles[1]
                v.faults.rc_takeover_at = v.model.t + 1.0
        mgr.crew.event = event
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=60),
                   on_fleet=fleets.append, on_manager=hook)
    ev = events(tmp_path)
    take = [e for e in ev if e["event"] == "pilot_takeover"]
    assert len(take) == 1 and take[0]["vehicle"] == 2
    kinds = [e["event"] for e in ev]
    assert kinds.index("ending") < kinds.index("pilot_takeover") < kinds.index("landed")
    v = fleets[0].vehicles[1].model
    assert v.armed and not v.landed and v.mode is Mode.POSCTL
    assert all(w.model.landed and not w.model.armed for k, w in enumerate(fleets[0].vehicles) if k != 1)
    assert s["outcome"] == "completed"


async def test_a_setpoint_send_that_fails_is_reported_and_the_stream_goes_on(tmp_path):
    """A send raising inside vehicle 2's setpoint stream (a bug, a full socket buffer) is a stream_fault event,
    and the stream keeps going: the vehicle stays in OFFBOARD and in the mission."""
    m = small_mission()

    def failing_send(mgr):
        ln = mgr.fleet[1].link
        real, calls = ln._send, {"n": 0}

        def send(target):
            calls["n"] += 1
            if calls["n"] in (40, 41, 42):
                raise OSError("send failed")
            real(target)
        ln._send = send
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=60),
                   on_manager=failing_send)
    ev = events(tmp_path)
    faults = [e for e in ev if e["event"] == "stream_fault"]
    assert faults and faults[0]["vehicle"] == 2 and "send failed" in faults[0]["error"]
    assert "vehicle_out" not in [e["event"] for e in ev] and s["outcome"] == "completed"


async def test_a_setting_whose_answer_is_lost_is_asked_again(tmp_path):
    """A lossy radio loses one answer of a vehicle's settings: the preflight asks again instead of refusing."""
    lost = []

    def on_manager(mgr):
        link = mgr.fleet[0].link
        read = link.get_param

        async def once_lost(name, integer):
            if name not in lost:
                lost.append(name)
                raise LinkError(f"read {name} failed: TIMEOUT")
            return await read(name, integer)
        link.get_param = once_lost
    s = await demo(3, tmp_path, "memory", mission=small_mission(), on_manager=on_manager,
                   settings=FlightConfig(end_fraction=0.5, time_limit=30))
    assert s["completed"] and lost
    retries = [e for e in events(tmp_path) if e["event"] == "retry" and e["step"].startswith("read ")]
    assert {e["step"] for e in retries} == {f"read {n}" for n in lost}
