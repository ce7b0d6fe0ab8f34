"""The height a flight takes: LOCAL_POSITION_NED z against home's local z, not PX4's jumpy relative_alt, with
the estimator's height resets taken out; and the emulator reports both as PX4 SIH does."""
import asyncio

import numpy as np
import pytest

from fleet_bridge.flight import FlyRequest, fly, start_homes
from fleet_bridge.link import VehicleState
from fleet_bridge.mavlink_link import MavlinkLink
from fleet_bridge.memory_link import MemoryFleet
from mission.config import FlightConfig
from sim.emulator import EmulatedFleet
from sim.telemetry import message
from sim.vehicle import Mode, Vehicle

from .conftest import free_udp_base
from .test_bridge import read_ts
from .test_planning import mission

HOME = (44.59, 7.49, 300.0)


def feed(st: VehicleState, name: str, f: dict) -> None:
    st.apply(name, f, 0.0)


def test_height_is_the_local_z_against_home_not_relative_alt():
    st = VehicleState(1)
    feed(st, "GLOBAL_POSITION_INT", {"time_boot_ms": 1000, "lat": 0, "lon": 0, "alt": 311_900, "relative_alt": 11_900,
                                     "vx": 0, "vy": 0, "vz": 0})
    assert st.height == 11.9                      # nothing better yet: relative_alt
    feed(st, "HOME_POSITION", {"latitude": 0, "longitude": 0, "altitude": 300_000, "x": 1.0, "y": 2.0, "z": -0.2})
    feed(st, "LOCAL_POSITION_NED", {"time_boot_ms": 1000, "x": 0.0, "y": 0.0, "z": -10.1, "vx": 0, "vy": 0, "vz": 0})
    assert abs(st.height - 9.9) < 1e-9 and st.alt_rel == 11.9


def test_an_estimator_height_reset_is_taken_out_and_a_climb_is_not():
    st = VehicleState(1)
    feed(st, "HOME_POSITION", {"latitude": 0, "longitude": 0, "altitude": 0, "x": 0.0, "y": 0.0, "z": 0.0})
    z = -10.0
    for k in range(40):                            # a climb at 1 m/s (z falls 0.05 m a message) ...
        z -= 0.05
        feed(st, "LOCAL_POSITION_NED", {"time_boot_ms": 1000 + 50 * k, "x": 0, "y": 0, "z": z, "vx": 0, "vy": 0,
                                        "vz": -1.0})
    assert abs(st.height - 12.0) < 1e-9 and st.z_resets == 0.0
    # ... then the estimator moves its origin by 1.5 m at once: the vehicle did not move
    feed(st, "LOCAL_POSITION_NED", {"time_boot_ms": 3050, "x": 0, "y": 0, "z": z + 1.5, "vx": 0, "vy": 0, "vz": 0.0})
    assert abs(st.height - 12.0) < 1e-9 and abs(st.z_resets - 1.5) < 1e-9


def test_the_emulator_reports_a_smooth_local_height_and_a_jumpy_relative_alt():
    v = Vehicle(1)
    v.armed, v.landed = True, False
    v.pos[:] = (0.0, 0.0, -10.0)
    v.vel[:] = (5.0, 0.0, 0.0)
    rel, local = [], []
    for k in range(6000):                          # 120 s at 50 Hz, at 5 m/s (position kept: only the estimate)
        v.t += 0.02
        v.estimate.step(0.02, 5.0)
        if k % 2:
            g = message(v, HOME, 33)[1]
            lo = message(v, HOME, 32)[1]
            rel.append(g["relative_alt"] / 1000.0)
            local.append(-lo["z"])
    rel, local = np.array(rel), np.array(local)
    assert np.abs(np.diff(local)).max() < 0.1                 # the local height moves smoothly ...
    assert 0.2 < local.std() < 0.6                            # ... and wanders off the vehicle's, as SIH's
    assert np.abs(np.diff(rel)).max() > 1.0                   # relative_alt jumps by metres between messages
    assert np.mean(np.abs(np.diff(rel)) > 0.5) > 0.01


def _home(z: float, alt_mm: int, x: float = 0.0, y: float = 0.0) -> dict:
    return {"latitude": 445_905_605, "longitude": 74_917_301, "altitude": alt_mm, "x": x, "y": y, "z": z}


def _heartbeat(armed: bool) -> dict:
    return {"autopilot": 12, "base_mode": 129 if armed else 1, "custom_mode": 0}


def _at(z: float) -> dict:
    return {"time_boot_ms": 1000, "x": 0.0, "y": 0.0, "z": z, "vx": 0, "vy": 0, "vz": 0}


def test_from_take_off_to_disarming_home_keeps_the_altitude_of_the_ground_it_took_off_from():
    """What PX4 SIH sent (2026-12-24, one vehicle flown 25 m and landed; HOME_POSITION at 4 Hz): home set at
    arming (z -0.50), then moved by PX4's altitude correction in the air and on the ground again (z -1.33 to
    +0.79 while the local z stood at -0.3), and set where it landed at disarming, just before the disarmed
    heartbeat. The height stays against the take-off ground until the vehicle disarms (it read 0.75 m on the
    ground before), and is kept as the landed height; then home is PX4's again."""
    st = VehicleState(1)
    feed(st, "HEARTBEAT", _heartbeat(True))
    feed(st, "EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": 1})
    feed(st, "HOME_POSITION", _home(-0.50, 147))               # set at arming, where it stands
    feed(st, "LOCAL_POSITION_NED", _at(-10.50))
    assert abs(st.height - 10.0) < 1e-9
    feed(st, "EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": 2})
    feed(st, "HOME_POSITION", _home(0.79, -1135))              # PX4's correction: home 1.29 m lower
    assert abs(st.height - 10.0) < 1e-9 and st.home is not None and st.home[2] == 0.147
    feed(st, "EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": 1})
    feed(st, "LOCAL_POSITION_NED", _at(-0.34))                 # down, still armed, and PX4 goes on moving home
    feed(st, "HOME_POSITION", _home(0.40, -743))
    assert abs(st.height + 0.16) < 1e-9
    feed(st, "HOME_POSITION", _home(-0.25, -96, x=25.44, y=-0.71))     # home set where it landed ...
    assert abs(st.height + 0.16) < 1e-9 and st.home_local == (25.44, -0.71, -0.50)
    assert st.landed_height is None
    feed(st, "HEARTBEAT", _heartbeat(False))                  # ... then the disarmed heartbeat
    assert abs(st.height + 0.16) < 1e-9
    feed(st, "HOME_POSITION", _home(-1.33, 978, x=25.44, y=-0.71))     # disarmed: home is PX4's
    assert abs(st.height + 0.99) < 1e-9 and st.home[2] == 0.978
    assert st.landed_height is not None and abs(st.landed_height + 0.16) < 1e-9     # what it read as it disarmed
    feed(st, "HEARTBEAT", _heartbeat(True))                   # armed again: PX4 sets home where it arms
    feed(st, "HOME_POSITION", _home(-0.34, 140, x=25.44, y=-0.71))
    assert abs(st.height) < 1e-9 and st.home[2] == 0.140 and st.landed_height is None


def test_the_ground_a_take_off_climbs_from_is_the_global_estimate_not_px4s_first_home():
    """What PX4 SIH sent before and at its first arming (2026-12-23, test_faults_injected_into_px4's vehicle 1):
    HOME_POSITION from the GNSS (altitude -0.788, z 0) while GLOBAL_POSITION_INT's altitude plus the local z
    stood at the origin's 0.179. A take-off to that home's altitude plus z_c ended at 9.1 m."""
    st = VehicleState(1)
    feed(st, "HEARTBEAT", _heartbeat(False))
    feed(st, "HOME_POSITION", _home(0.0, -788))
    feed(st, "LOCAL_POSITION_NED", _at(0.004))
    feed(st, "GLOBAL_POSITION_INT", {"time_boot_ms": 1000, "lat": 445_905_605, "lon": 74_917_301, "alt": 175,
                                     "relative_alt": 197, "vx": 0, "vy": 0, "vz": 0, "hdg": 0})
    assert abs(st.ground_amsl - 0.175) < 1e-9                   # where it stands, not home's -0.788
    feed(st, "HEARTBEAT", _heartbeat(True))
    feed(st, "HOME_POSITION", _home(0.0048, 173))               # set at arming, from the estimate
    feed(st, "EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": 2})
    feed(st, "LOCAL_POSITION_NED", _at(-9.1))
    feed(st, "GLOBAL_POSITION_INT", {"time_boot_ms": 1500, "lat": 445_905_605, "lon": 74_917_301, "alt": 9280,
                                     "relative_alt": 8836, "vx": 0, "vy": 0, "vz": 0, "hdg": 0})
    assert abs(st.ground_amsl - 0.1752) < 1e-3                  # in the air: its altitude less its height


async def test_an_emulated_take_off_climbs_z_c_above_the_ground_though_px4s_first_home_is_a_metre_low():
    """The emulated PX4 sets its first home from the GNSS altitude, as SIH does; here 1 m low. The
    pymavlink take-off (param 7 above sea level) still ends at z_c, measured as the flight measures it."""
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=4.0) as fleet:
        model = fleet.vehicles[0].model
        model.estimate.JUMP_RATE, model.estimate.global_offset = 0.0, -1.0      # the GNSS 1 m low, and staying
        link = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await link.connect()
        try:
            while link.state.home is None or link.state.alt_amsl != link.state.alt_amsl:
                await asyncio.sleep(0.05)
            assert link.state.home[2] - fleet.homes[0][2] < -0.99            # PX4's first home: a metre low
            await link.arm()
            await link.takeoff(10.0)
            end = fleet.t + 30.0
            while not (model.mode is Mode.HOLD and model.altitude > 5.0):
                assert fleet.t < end, model.events[-3:]
                await asyncio.sleep(0.05)
            await fleet.sleep(4.0)              # Hold climbs the last NAV_MC_ALT_RAD, slowing down, as PX4's
            # settled within 0.15 m of z_c (PX4 SIH took off to 9.73-10.07 m), where the first home's altitude
            # put it 1 m low
            assert abs(link.state.height - 10.0) < 0.15 and abs(model.reported_altitude - 10.0) < 0.15
        finally:
            await link.close()


def test_the_emulated_px4_corrects_home_altitude_for_two_minutes_after_take_off():
    """As PX4 SIH does: HOME_POSITION's altitude and z move together, in steps 2 s apart, for 120 s after
    take-off, then stay; re-armed, home is where the vehicle arms."""
    v = Vehicle(3)
    v.arm(force=True)
    seen = []
    for k in range(200 * 50):
        v.t += 0.02
        v.estimate.step(0.02, 4.0, v.t)
        if k % 25 == 0:
            h = message(v, HOME, 242)[1]
            seen.append((v.t, h["z"], h["altitude"] / 1000.0 - HOME[2]))
    a = np.array(seen)
    assert np.allclose(a[:, 1], -a[:, 2], atol=1e-3)            # the altitude and z move together
    early, late = a[a[:, 0] <= 120.0], a[a[:, 0] > 122.5]
    steps = np.flatnonzero(np.abs(np.diff(early[:, 1])) > 1e-9)
    assert len(steps) > 30 and np.ptp(early[:, 1]) > 1.0         # dozens of corrections, a metre apart
    assert np.ptp(late[:, 1]) == 0.0                             # then none
    v.estimate.home_set()
    assert message(v, HOME, 242)[1]["z"] == 0.0


def _landed_height(v: Vehicle) -> float:
    return message(v, HOME, 242)[1]["z"] - message(v, HOME, 32)[1]["z"]


def test_the_emulated_px4_sets_home_where_it_lands_at_disarming():
    """As PX4 SIH did 25 m from where it took off: landed and disarmed, home is set where the vehicle stands
    (HOME_POSITION's position, z and altitude) and PX4's altitude correction starts from there; a vehicle
    back within 1 m of home keeps it."""
    for away, moved in ((25.0, True), (0.6, False)):
        v = Vehicle(2)
        v.arm(force=True)
        v.takeoff(10.0)
        for _ in range(40 * 50):                   # 40 s: up, and PX4's corrections move home meanwhile
            v.step(0.02)
        v.pos[:2] = v.hold_point[:2] = (away, 0.0)
        v.land()
        while v.armed:
            v.step(0.02)
            assert v.t < 120.0
        v.step(0.02)
        h = message(v, HOME, 242)[1]
        if moved:
            assert abs(h["x"] - away) < 0.5 and abs(_landed_height(v)) < 0.05
            assert abs((h["latitude"] * 1e-7 - HOME[0]) * 111_132 - away) < 0.6
            assert abs(h["altitude"] / 1000.0 - HOME[2] + h["z"]) < 0.01
        else:
            assert h["x"] == 0.0 and h["latitude"] == round(HOME[0] * 1e7)
            assert abs(_landed_height(v) + v.estimate.home_shift) < 0.05


@pytest.mark.looptime
@pytest.mark.parametrize("execution", ["offboard", "mission"])
async def test_the_height_is_held_above_the_ground_while_px4_moves_home(tmp_path, execution):
    """The emulated PX4 corrects home's altitude after take-off as PX4 SIH does (0.6 m up on average, every
    2 s for 120 s). In offboard the height is held against the ground the vehicle took off from, and the lanes
    flown as missions are uploaded above sea level from home's altitude at upload: within 0.5 m of z_c for
    99 % of the coverage on both. (Against the moving home the offboard flight held 86 %; relative mission
    altitudes, which PX4 moves with home, 41 %: PX4's own ULog ground truth had them 1.2 m high.)"""
    m = mission(plan={"planner": "auto", "execution": execution})
    settings = FlightConfig(end_fraction=0.0, time_limit=100.0, setpoint="velocity")
    moved = [0.0, 0.0, 0.0]
    async with MemoryFleet(homes=start_homes(m)) as mem:
        async def watch_homes() -> None:         # how far each emulated PX4 moved its home during the flight
            while True:
                for k, mv in enumerate(mem.vehicles):
                    moved[k] = max(moved[k], abs(mv.model.estimate.home_shift))
                await asyncio.sleep(0.5)
        watching = asyncio.create_task(watch_homes())
        s = await fly(FlyRequest(m, [], tmp_path / "run", "memory", settings=settings, accept_risk=True),
                      links=list(mem.links()))
        watching.cancel()
    assert s["outcome"] == "completed" and min(moved) > 0.5, moved          # home was moved, by decimetres
    _, a = read_ts(tmp_path / "run")
    z = a[:, -3:]
    assert np.mean(np.abs(z - m.fleet.z_c) <= 0.5) >= 0.99
