"""The autopilot's own geofence: the emulator's fence protocol and GF_ACTION, both backends' upload and
read-back, and the manager that uploads the flight box before take-off (real PX4: test_px4.py)."""
import asyncio
import json

import numpy as np
import pymap3d
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.flight import demo
from fleet_bridge.manager import PreflightError
from fleet_bridge.mavlink_link import MavlinkLink
from mission.config import FlightConfig
from mission.vehicle.px4 import Mode
from sim.emulator import EmulatedFleet
from sim.vehicle import Vehicle

from .conftest import free_udp_base
from .test_bridge import events
from .test_manager import once_in_offboard, small_mission

HOME = (47.397742, 8.545594, 488.0)


def square(half: float, home=HOME) -> list[tuple[float, float]]:
    return [tuple(float(v) for v in pymap3d.ned2geodetic(n, e, 0.0, *home)[:2])
            for n, e in ((-half, -half), (-half, half), (half, half), (half, -half))]


def flying(v: Vehicle, seconds: float = 12.0) -> None:
    v.arm()
    v.takeoff(5.0)
    while v.t < seconds:
        v.step(0.02)
    assert v.altitude > 4.5


@pytest.mark.parametrize("action, mode, armed", [(0, "HOLD", True), (1, "OFFBOARD", True), (2, "HOLD", True),
                                                 (3, "RTL", True), (5, "LAND", True), (4, "HOLD", False)])
def test_gf_action_decides_what_a_breach_does(action, mode, armed):
    v = Vehicle(1)
    v.params["GF_ACTION"] = action
    v.fence = np.array([[-10.0, -10.0], [-10.0, 10.0], [10.0, 10.0], [10.0, -10.0]])
    flying(v)
    if action == 0:
        v.request_mode(Mode.HOLD)        # stays in the mode it had, whatever it was
    else:
        v.offboard_setpoint(1, 0xDC7, (0, 0, 0), (0.0, 3.0, 0.0))
        v.request_mode(Mode.OFFBOARD)
    t_end = v.t + 10.0
    while v.t < t_end:
        if v.mode is Mode.OFFBOARD:
            v.offboard_setpoint(1, 0xDC7, (0, 0, 0), (0.0, 3.0, 0.0))
        v.step(0.02)
    texts = [t for _, t in v.texts]
    assert v.mode.name == mode and v.armed is armed
    assert ("Geofence: approaching or outside geofence" in texts) is (action != 0)
    assert ("Failsafe activated" in texts) is (action not in (0, 1))
    if action == 4:                      # flight termination: motors off, it comes down
        assert v.altitude < 5.0
    if action in (2, 5):                 # held (or landing) a few metres past the fence, as PX4 measured
        assert 10.0 < v.pos[1] < 15.0


def test_a_vehicle_back_inside_is_watched_again():
    v = Vehicle(1)
    v.fence = np.array([[-10.0, -10.0], [-10.0, 10.0], [10.0, 10.0], [10.0, -10.0]])
    flying(v)
    v.pos[1] = 12.0
    v.step(0.02)
    assert v.mode is Mode.HOLD
    v.pos[1] = 0.0
    v.hold_point = v.pos.copy()
    v.request_mode(Mode.POSCTL)
    v.step(0.02)
    v.pos[1] = 11.0
    v.step(0.02)
    assert v.mode is Mode.HOLD and sum("Failsafe" in t for _, t in v.texts) == 2


async def _raw(base: int):
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base}", source_system=255)
    hb = None
    while hb is None:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=False)
        await asyncio.sleep(0.05)
    return gcs


async def _answer(gcs, types: list[str], timeout: float = 3.0):
    end = asyncio.get_running_loop().time() + timeout
    while asyncio.get_running_loop().time() < end:
        m = gcs.recv_match(type=types, blocking=False)
        if m is not None:
            return m
        await asyncio.sleep(0.01)
    return None


@pytest.mark.parametrize("command, count, why", [
    (mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 2, "Fence: too few vertices"),
    (mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, 4, "Fence: only one inclusion polygon is supported")])
async def test_fences_the_emulator_cannot_keep_are_refused_not_ignored(command, count, why):
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base) as fleet:
        gcs = await _raw(base)
        gcs.mav.mission_count_send(1, 1, count, mav.MAV_MISSION_TYPE_FENCE)
        for seq, (lat, lon) in enumerate(square(5.0)[:count]):
            req = await _answer(gcs, ["MISSION_REQUEST_INT"])
            assert req is not None and req.seq == seq and req.mission_type == mav.MAV_MISSION_TYPE_FENCE
            gcs.mav.mission_item_int_send(1, 1, seq, 0, command, 0, 0, count, 0, 0, 0, int(lat * 1e7), int(lon * 1e7),
                                          0, mav.MAV_MISSION_TYPE_FENCE)
        ack = await _answer(gcs, ["MISSION_ACK"])
        said = await _answer(gcs, ["STATUSTEXT"])          # what a ground station shows its operator
        gcs.close()
    assert ack is not None and ack.type == mav.MAV_MISSION_UNSUPPORTED
    assert said is not None and said.text == why and said.severity == mav.MAV_SEVERITY_CRITICAL
    assert fleet.vehicles[0].model.fence is None


async def test_a_rally_upload_is_unsupported_and_the_fence_list_empty():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base):
        gcs = await _raw(base)
        gcs.mav.mission_count_send(1, 1, 3, mav.MAV_MISSION_TYPE_RALLY)
        ack = await _answer(gcs, ["MISSION_ACK"])
        gcs.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_FENCE)
        count = await _answer(gcs, ["MISSION_COUNT"])
        gcs.close()
    assert ack.type == mav.MAV_MISSION_UNSUPPORTED and ack.mission_type == mav.MAV_MISSION_TYPE_RALLY
    assert count.count == 0 and count.mission_type == mav.MAV_MISSION_TYPE_FENCE


async def test_a_mission_uploads_beside_the_fence_and_one_the_vehicle_cannot_fly_is_refused():
    """Waypoints and a speed change go up as the vehicle's mission (read back, the fence untouched); a mission
    with an item it does not fly (a landing) is refused, not half flown, and the last one stays."""
    from fleet_bridge.lane_mission import lane_items
    from fleet_bridge.link import LinkError, MissionItem
    from fleet_bridge.mavlink_link import MavlinkLink
    from mission.frames import FieldFrame

    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, homes=[HOME]) as fleet:
        ln = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await ln.connect()
        try:
            await ln.upload_fence(square(20.0))
            items = lane_items(np.array([[0.0, 10.0], [5.0, 10.0]]), FieldFrame(HOME, 0.0), 10.0, 4.0)
            await ln.upload_mission(items)
            flight = fleet.vehicles[0].model.mission
            steps = [(st.command, round(float(st.ne[0]), 2), round(float(st.ne[1]), 2), st.alt) for st in flight.steps]
            with pytest.raises(LinkError, match="mission refused: MAV_MISSION_UNSUPPORTED"):
                await ln.upload_mission([*items, MissionItem(mav.MAV_CMD_NAV_LAND, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT)])
            kept = len(fleet.vehicles[0].model.mission.steps)
            back = await ln.download_fence()
        finally:
            await ln.close()
    assert steps == [(mav.MAV_CMD_DO_CHANGE_SPEED, 0.0, 0.0, 0.0), (mav.MAV_CMD_NAV_WAYPOINT, 10.0, 0.0, 10.0),
                     (mav.MAV_CMD_NAV_WAYPOINT, 10.0, 5.0, 10.0)]
    assert kept == 3 and len(back) == 4


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_both_backends_upload_and_read_back_a_fence(backend):
    from fleet_bridge.flight import make_link
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, homes=[HOME]) as fleet:
        ln = make_link(f"udpin://0.0.0.0:{base}", backend, None, None)
        await ln.connect()
        try:
            await ln.upload_fence(square(20.0))
            back = await ln.download_fence()
            model_fence = fleet.vehicles[0].model.fence.copy()
            await ln.upload_fence([])                 # cleared
            cleared = await ln.download_fence()
        finally:
            await ln.close()
    assert np.abs(np.array(back) - np.array(square(20.0))).max() < 2e-7
    assert np.allclose(np.abs(model_fence), 20.0, atol=0.05) and cleared == []
    assert fleet.vehicles[0].model.fence is None


async def test_a_fence_goes_up_over_a_lossy_link():
    """20 % loss each way: items and acknowledgements get lost; both sides ask again until it is through."""
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, homes=[HOME], loss=0.2, seed=3) as fleet:
        ln = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await ln.connect(timeout=30)
        try:
            for _ in range(3):
                await ln.upload_fence(square(15.0))
                back = await ln.download_fence()
                assert np.abs(np.array(back) - np.array(square(15.0))).max() < 2e-7
        finally:
            await ln.close()
    assert fleet.vehicles[0].stats.dropped_in > 0 and fleet.vehicles[0].stats.dropped_out > 0


# -- the manager (in-memory vehicles, virtual time) -------------------------------------------------------------
@pytest.mark.looptime
async def test_the_flight_box_is_every_vehicles_fence_before_take_off(tmp_path):
    m = small_mission()
    fleets = []
    await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.6, time_limit=30),
               on_fleet=fleets.append)
    ev = events(tmp_path)
    kinds = [e["event"] for e in ev]
    fence = ev[kinds.index("fence")]
    assert kinds.index("fence") < kinds.index("arming")
    assert all(r["ok"] and "read back identical" in r["detail"] for r in fence["report"]) and len(fence["report"]) == 3
    for mv in fleets[0].vehicles:
        ne = mv.model.fence
        # the flight box plus 3 m, in each vehicle's own frame from its home: 4 corners, all vehicles alike
        assert ne.shape == (4, 2)
    spans = [np.ptp(mv.model.fence, axis=0) for mv in fleets[0].vehicles]
    assert np.allclose(spans, spans[0], atol=0.01)


@pytest.mark.looptime
async def test_a_breach_hands_the_vehicle_to_its_autopilot_named(tmp_path):
    """Vehicle 1 drifts out of its fence (a fence shrunk under it): PX4's Hold takes it; the bridge names the
    geofence failsafe, never commands it again, and the others finish."""
    m = small_mission()
    fleets = []

    def shrink(v):
        n, e = v.pos[:2]
        v.fence = np.array([[n + 50, e + 50], [n + 50, e + 60], [n + 60, e + 60], [n + 60, e + 50]])
    s = await demo(3, tmp_path, "memory", mission=m, settings=FlightConfig(end_fraction=0.3, time_limit=60),
                   on_fleet=fleets.append, on_manager=lambda mgr: once_in_offboard(fleets, 0, 3.0, shrink))
    fs = [e for e in events(tmp_path) if e["event"] == "autopilot_failsafe"]
    assert len(fs) == 1 and fs[0]["vehicle"] == 1 and fs[0]["mode"] == "HOLD"
    assert fs[0]["autopilot_says"] == ["Geofence: approaching or outside geofence", "Failsafe activated"]
    assert fs[0]["cause"] == "fence"
    v = fleets[0].vehicles[0].model
    assert v.mode is Mode.HOLD and v.armed and not v.landed
    assert s["outcome"] == "completed"


@pytest.mark.looptime
@pytest.mark.parametrize("text_after", [0.2, None])
async def test_a_failsafe_named_after_its_mode_is_still_named(tmp_path, text_after):
    """ArduCopter shows the failsafe's mode (HEARTBEAT) before the warning that names it ("GCS Failsafe", its
    tlogs): vehicle 1 goes to Hold on its own and says why only once the bridge has handed it over, or never.
    The one autopilot_failsafe event names the cause when it comes, else None, and is written before the end."""
    fleets = []

    def failsafe(mgr):
        async def play():
            v = fleets[0].vehicles[0].model
            while v.mode is not Mode.OFFBOARD:
                await asyncio.sleep(0.1)
            await asyncio.sleep(3.0)
            v.request_mode(Mode.HOLD)
            while not mgr.crew.fleet[0].handed_over:
                await asyncio.sleep(0.02)
            if text_after is not None:
                await asyncio.sleep(text_after)
                v.say(mav.MAV_SEVERITY_WARNING, "Geofence: approaching or outside geofence")
        asyncio.get_running_loop().create_task(play())
    s = await demo(3, tmp_path, "memory", mission=small_mission(), settings=FlightConfig(end_fraction=0.3,
                   time_limit=60), on_fleet=fleets.append, on_manager=failsafe)
    ev = events(tmp_path)
    kinds = [e["event"] for e in ev]
    fs = [e for e in ev if e["event"] == "autopilot_failsafe"]
    assert len(fs) == 1 and fs[0]["vehicle"] == 1 and fs[0]["mode"] == "HOLD", fs
    assert fs[0]["cause"] == ("fence" if text_after is not None else None), fs
    assert kinds.index("autopilot_failsafe") < kinds.index("end")
    assert s["vehicles"]["1"]["phase"] == "failsafe"


@pytest.mark.looptime
async def test_no_fence_is_a_warning_and_uploads_nothing(tmp_path):
    fleets = []
    await demo(3, tmp_path, "memory", mission=small_mission(),
               settings=FlightConfig(end_fraction=0.6, time_limit=20, fence=False), on_fleet=fleets.append)
    ev = events(tmp_path)
    assert "fence" not in [e["event"] for e in ev]
    assert any(e["event"] == "warning" and "--no-fence" in e["text"] for e in ev)
    assert all(mv.model.fence is None for mv in fleets[0].vehicles)


@pytest.mark.looptime
async def test_a_fence_read_back_different_arms_nobody(tmp_path):
    """An autopilot that keeps another fence than the one sent (a stale one, a lossy store): refused."""
    fleets = []

    def corrupt(mgr):
        ln = mgr.fleet[1].link

        async def other():
            return square(100.0)
        ln.download_fence = other
    with pytest.raises(PreflightError, match="vehicle 2 geofence"):
        await demo(3, tmp_path, "memory", mission=small_mission(), on_fleet=fleets.append, on_manager=corrupt)
    assert not any(mv.model.armed for mv in fleets[0].vehicles)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] is False


def test_inside_polygon_agrees_with_matplotlib_on_random_polygons():
    """The vehicles' fence test (an edge loop, at every physics step) against matplotlib's point-in-polygon."""
    from matplotlib.path import Path

    from mission.coverage.geometry import inside_polygon

    rng = np.random.default_rng(3)
    for k in (3, 4, 7, 25):
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        poly = np.c_[np.cos(ang), np.sin(ang)] * rng.uniform(20, 50, (k, 1))
        pts = rng.uniform(-60, 60, (1000, 2))
        ours = np.array([inside_polygon(poly, q) for q in pts])
        assert 0 < ours.sum() < len(pts)
        assert (ours == Path(poly).contains_points(pts)).all()
