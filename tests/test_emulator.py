"""The MAVLink emulator flown by real clients: MAVSDK 4.x and plain pymavlink."""
import asyncio
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import VelocityNedYaw
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.link import LinkError
from fleet_bridge.mavlink_link import MavlinkLink
from mission.vehicle.px4 import Mode
from sim.emulator import EmulatedFleet

from .conftest import free_udp_base
from .test_planning import _off_path


async def _mavsdk_system(port: int):
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await sdk.add_any_connection(f"udpin://0.0.0.0:{port}")
    system = await sdk.first_autopilot(10.0)
    assert system is not None, f"no autopilot on {port}"
    return sdk, system


async def _until(cond, fleet, sim_timeout, what):
    end = fleet.t + sim_timeout
    while not cond():
        assert fleet.t < end, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


async def _mavsdk_flight(fleet, index, port, vel=(1.0, 0.5, 0.0), fly_s=4.0):
    sdk, system = await _mavsdk_system(port)
    try:
        return await _fly(fleet, index, system, vel, fly_s)
    finally:
        sdk.destroy()      # explicitly: MAVSDK aborts the process when the garbage collector does it


async def _fly(fleet, index, system, vel, fly_s):
    tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    ev = fleet.vehicles[index]
    for _ in range(100):
        if await tel.health_all_ok():
            break
        await asyncio.sleep(0.1)
    assert await tel.health_all_ok()
    await act.arm()
    await act.takeoff()
    alt = ev.model.params["MIS_TAKEOFF_ALT"]
    await _until(lambda: ev.model.mode is Mode.HOLD and ev.model.altitude > alt - 0.1, fleet, 20, "takeoff")
    assert abs(ev.model.altitude - alt) < 0.2
    await off.set_velocity_ned(VelocityNedYaw(*vel, 0.0))
    # PX4 refuses OFFBOARD until setpoints stream (> 2 Hz); on a lossy link the first ones may all be lost
    await _until(ev.model.setpoints_streaming, fleet, 5, "the setpoint stream")
    await off.start()
    await _until(lambda: ev.model.mode is Mode.OFFBOARD, fleet, 2, "offboard")
    p0, t0 = ev.model.pos.copy(), fleet.t
    await fleet.sleep(fly_s)
    moved, dt = ev.model.pos - p0, fleet.t - t0
    expect = np.array(vel) * dt
    # the response measured on PX4 SITL (SIH): about 75-80 % of the velocity at once, the rest slowly
    ratio = np.hypot(*moved[:2]) / np.hypot(*expect[:2])
    cos = moved[:2] @ expect[:2] / (np.hypot(*moved[:2]) * np.hypot(*expect[:2]))
    assert 0.6 <= ratio <= 1.0 and cos > 0.99, (moved, expect)
    await off.stop()
    await act.land()
    await _until(lambda: not ev.model.armed, fleet, 30, "landing and disarm")
    assert ev.model.landed
    return ev


async def test_mavsdk_flies_three_vehicles():
    base = free_udp_base(3)
    async with EmulatedFleet(3, base_port=base, speed_factor=2.0) as fleet:
        evs = await asyncio.gather(*(_mavsdk_flight(fleet, i, base + i) for i in range(3)))
    for ev in evs:
        s = ev.model.stats
        assert s.count > 20
        # MAVSDK streams at 20 Hz of wall time = 10 Hz here; the gaps stay far below COM_OF_LOSS_T
        assert 0 < s.max_gap_offboard < 0.5, s.max_gap_offboard     # PX4 needs > 2 Hz
        assert np.median(s.gaps) < 0.15
        assert ev.stats.rx_bad == 0


async def test_pymavlink_client_flies_by_hand():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=2.0) as fleet:
        ev = fleet.vehicles[0]
        link = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await link.connect()
        assert link.state.sysid == 1 and link.state.home is not None
        await link.arm()
        await link.takeoff(4.0)
        await _until(lambda: ev.model.altitude > 3.9 and ev.model.mode is Mode.HOLD, fleet, 20, "takeoff")
        link.set_velocity(0.0, 1.0, 0.0)
        await link.start_offboard()
        p0 = ev.model.pos.copy()
        for _ in range(40):
            link.set_velocity(0.0, 1.0, 0.0)
            await asyncio.sleep(0.05)
        assert ev.model.mode is Mode.OFFBOARD
        assert ev.model.pos[1] - p0[1] > 1.0 and abs(ev.model.pos[0] - p0[0]) < 0.2
        assert link.state.mode == "OFFBOARD"
        await link.hold()
        await link.land()
        await _until(lambda: not ev.model.armed, fleet, 30, "landing")
        assert await link.get_param("MAV_SYS_ID", True) == 1
        await link.close()


async def test_a_held_up_emulator_waits_instead_of_judging_the_stream_lost():
    """The emulator's process held up for 0.4 s at 4x (a loaded machine: 1.6 s of its time) with setpoints
    still coming: its clock waits, so the vehicle stays in OFFBOARD. Caught up in one go, it had judged the
    stream lost (COM_OF_LOSS_T 1 s) and flown every vehicle home (seen in a CI run)."""
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=4.0) as fleet:
        ev = fleet.vehicles[0]
        link = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await link.connect()
        await link.arm()
        await link.takeoff(4.0)
        await _until(lambda: ev.model.altitude > 3.9 and ev.model.mode is Mode.HOLD, fleet, 20, "takeoff")
        link.set_velocity(0.0, 1.0, 0.0)
        await link.start_offboard()
        await fleet.sleep(1.0)
        assert ev.model.mode is Mode.OFFBOARD
        t0 = fleet.t
        time.sleep(0.4)  # noqa: ASYNC251 - the whole process held up: the loop runs nothing meanwhile
        await fleet.sleep(1.0)
        assert ev.model.mode is Mode.OFFBOARD, ev.model.events[-3:]
        assert fleet.t - t0 < 1.6             # it did not run the held-up time through at once
        await link.close()


async def test_refusals_as_px4_gives_them():
    base = free_udp_base(2)
    async with EmulatedFleet(2, base_port=base, speed_factor=2.0) as fleet:
        fleet.vehicles[1].faults.gps_loss_at = 0.0
        a = MavlinkLink(f"udpin://0.0.0.0:{base}")
        b = MavlinkLink(f"udpin://0.0.0.0:{base + 1}")
        await a.connect()
        await b.wait_for(lambda: True, 1, "")
        await asyncio.gather(b.connect(timeout=5), return_exceptions=True)   # no GPS: no position either
        # offboard without a setpoint stream: accepted while disarmed (as PX4 SITL does), refused when armed
        await a.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        await a.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3)
        await a.arm()
        with pytest.raises(LinkError, match="TEMPORARILY_REJECTED"):
            await a.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        await a.disarm()
        # unknown commands
        with pytest.raises(LinkError, match="UNSUPPORTED"):
            await a.command(31999)
        # arming without GPS
        with pytest.raises(LinkError, match="DENIED"):
            await b.arm()
        assert not fleet.vehicles[1].model.armed
        assert not b.state.gps_ok
        await a.close()
        await b.close()


async def test_offboard_loss_falls_back_to_the_configured_action():
    # 0 (Position) without RC is RTL, as PX4 SITL does; with RC (vehicle 2) it is Position
    actions = {0: Mode.RTL, 1: Mode.POSCTL, 3: Mode.RTL, 4: Mode.LAND, 5: Mode.HOLD}
    base = free_udp_base(len(actions))
    async with EmulatedFleet(len(actions), base_port=base, speed_factor=2.0) as fleet:
        links = [MavlinkLink(f"udpin://0.0.0.0:{base + i}") for i in range(len(actions))]
        await asyncio.gather(*(ln.connect() for ln in links))
        fleet.vehicles[1].model.rc = True
        for ln, act in zip(links, [0, 0, 3, 4, 5]):
            await ln.set_param("COM_OBL_RC_ACT", act, integer=True)
            assert await ln.get_param("COM_OBL_RC_ACT", True) == act
            await ln.arm()
            await ln.takeoff(3.0)
        await _until(lambda: all(ev.model.altitude > 2.9 for ev in fleet.vehicles), fleet, 20, "takeoff")
        for ln in links:
            await ln.start_offboard()
        await fleet.sleep(1.0)
        assert all(ev.model.mode is Mode.OFFBOARD for ev in fleet.vehicles)
        for ln in links:
            ln.streaming = False                     # the setpoint stream stops
        t_stop = fleet.t
        await fleet.sleep(1.5)
        for ev, mode in zip(fleet.vehicles, actions.values()):
            assert ev.model.mode is mode, (ev.sysid, ev.model.mode, mode)
            t_lost = next(t for t, what in ev.model.events if "offboard lost" in what)
            # not before COM_OF_LOSS_T = 1 s without setpoints, and at the physics step (20 ms) after it
            assert 1.0 < t_lost - ev.model.stats.last_t <= 1.0 + 0.021 + 1e-9
            assert ev.model.stats.last_t <= t_stop + 0.3
        await asyncio.gather(*(ln.close() for ln in links))


async def test_speed_factor_runs_simulated_time_faster():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=10.0) as fleet:
        link = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await link.connect()
        w0, t0 = time.monotonic(), link.state.t
        await link.arm()
        await link.takeoff(5.0)
        await fleet.sleep(60.0 - (fleet.t - t0))
        wall = time.monotonic() - w0
        sim = link.state.t - t0
        assert 59.0 <= sim <= 61.0
        assert 4.5 <= wall <= 9.0, wall                  # about 6 s of wall time
        # the vehicle's own clock and its messages agree with simulated time
        assert abs(link.state.t - fleet.vehicles[0].model.t) < 0.2
        # the takeoff profile ran on simulated time too: 5 m at 1.5 m/s takes > 3 s of it
        assert fleet.vehicles[0].model.altitude > 4.9
        await link.close()


async def test_mavsdk_flight_completes_with_20_percent_loss():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=2.0, loss=0.2) as fleet:
        ev = await _mavsdk_flight(fleet, 0, base, fly_s=3.0)
    assert ev.stats.dropped_in > 0 and ev.stats.dropped_out > 0


async def test_silent_vehicle_stops_heartbeats():
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, speed_factor=2.0) as fleet:
        link = MavlinkLink(f"udpin://0.0.0.0:{base}")
        await link.connect()
        fleet.vehicles[0].faults.silent_at = fleet.t + 0.5
        await fleet.sleep(1.0)
        hb = link.state.heartbeat_wall
        await fleet.sleep(3.0)
        assert link.state.heartbeat_wall == hb
        assert time.monotonic() - link.state.position_wall > 1.0
        await link.close()


def _valid_packets():
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    return [
        mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc),
        mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDC7, 0, 0, 0, 1e30, -1e30, float("nan"),
                                                          0, 0, 0, 0, 0).pack(enc),
        mav.MAVLink_command_long_message(1, 1, 176, 0, 1, 1e9, -5, 0, 0, 0, 0).pack(enc),
        mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", float("inf"), 6).pack(enc),
        mav.MAVLink_param_request_read_message(1, 1, b"", 30000).pack(enc),
        mav.MAVLink_command_long_message(1, 1, 511, 0, 33, -7, 0, 0, 0, 0, 0).pack(enc),
        mav.MAVLink_command_long_message(1, 1, 512, 0, 99999, 0, 0, 0, 0, 0, 0).pack(enc),
    ]


@settings(max_examples=300, deadline=None)
@given(data=st.lists(st.one_of(
    st.binary(max_size=300),
    st.tuples(st.sampled_from(range(7)), st.integers(0, 400), st.integers(0, 255)),
    st.tuples(st.sampled_from(range(7)), st.integers(1, 60)),
), max_size=8))
def test_receive_path_never_crashes_on_bad_bytes(data):
    """Random bytes, corrupted CRCs, truncated packets, odd values: never an exception."""
    fleet = EmulatedFleet(1)
    from sim.emulator import EmulatedVehicle
    ev = EmulatedVehicle(fleet, 0, fleet.homes[0])
    pkts = _valid_packets()
    for item in data:
        if isinstance(item, bytes):
            buf = item
        elif len(item) == 3:                         # flip a byte (bad CRC or field)
            p = bytearray(pkts[item[0]])
            p[item[1] % len(p)] ^= item[2] or 1
            buf = bytes(p)
        else:                                        # truncated
            buf = pkts[item[0]][:item[1]]
        ev.receive(buf)
        ev.tick(0.02)
    ev.receive(b"\xfd\x09\x00\x00\x00\xff\xbe\xff\xff\xff" + bytes(11))   # unknown message id
    for p in pkts:
        ev.receive(p)
    assert np.all(np.isfinite(ev.model.pos)) and np.all(np.isfinite(ev.model.vel))
    assert ev.model.params["COM_OBL_RC_ACT"] in range(8)


def test_position_and_mixed_setpoints_in_local_and_body_frames():
    from sim.vehicle import FRAME_BODY_NED, FRAME_LOCAL_NED, Vehicle

    v = Vehicle(1)
    v.arm()
    v.takeoff(5.0)
    for _ in range(500):
        v.step(0.02)
    assert v.mode is Mode.HOLD and abs(v.altitude - 5.0) < 0.1
    pos_only = 0b110111111000          # use x, y, z; ignore velocity, acceleration, yaw rate
    v.offboard_setpoint(FRAME_LOCAL_NED, pos_only, (3.0, -2.0, -5.0), (0, 0, 0))
    v.request_mode(Mode.OFFBOARD)
    for _ in range(600):
        v.offboard_setpoint(FRAME_LOCAL_NED, pos_only, (3.0, -2.0, -5.0), (0, 0, 0))
        v.step(0.02)
    assert np.allclose(v.estimated, [3.0, -2.0, -5.0], atol=0.05)     # PX4 holds its estimate there
    # body frame velocity: forward along the current yaw
    v.yaw = np.pi / 2                  # facing east
    for _ in range(150):
        v.offboard_setpoint(FRAME_BODY_NED, 0xDC7, (0, 0, 0), (1.0, 0.0, 0.0))
        v.step(0.02)
    assert v.vel[1] > 0.75 and abs(v.vel[0]) < 0.1      # PX4 SIH's response: about 80 % after 3 s
    # mixed: position with a velocity feed-forward
    mixed = 0b110111000000
    for _ in range(300):
        v.offboard_setpoint(FRAME_LOCAL_NED, mixed, (v.estimated[0], 10.0, -5.0), (0.0, 1.0, 0.0))
        v.step(0.02)
    assert v.pos[1] > 5.0 and abs(v.vel[0]) < 0.2


def test_takeoff_targets_and_rtl_as_px4_reads_them():
    """param7 AMSL below the vehicle: no climb ("Already higher than takeoff altitude"); NaN: MIS_TAKEOFF_ALT
    above it; a latitude/longitude: climb, then fly there; RTL near home: no climb to RTL_RETURN_ALT."""
    from sim.vehicle import Vehicle

    def run(v, seconds):
        for _ in range(int(seconds * 50)):
            v.step(0.02)

    v = Vehicle(1)
    v.arm()
    v.takeoff(-478.0)                                  # MAVProxy's `takeoff 10` on PX4: 10 m AMSL
    run(v, 5)
    assert v.mode is Mode.TAKEOFF and v.altitude < 0.01 and v.armed
    assert [t for _, t in v.texts] == ["Armed by external command", "Already higher than takeoff altitude"]
    v.texts.clear()
    v.takeoff(None)
    run(v, 12)
    assert abs(v.altitude - 2.5) < 0.2 and v.mode is Mode.HOLD
    assert [t for _, t in v.texts] == ["Using default takeoff altitude: 2.5 m", "Takeoff detected"]
    v.texts.clear()
    v.home_amsl = 488.0
    v.return_home()
    run(v, 30)
    assert not v.armed and v.landed
    texts = [t for _, t in v.texts]
    assert texts[0] == "RTL: start return at 490 m (2 m above destination)"      # no climb near home
    assert texts[1:] == ["RTL: land at destination", "Landing detected", "Disarmed by landing"]
    w = Vehicle(2)
    w.arm()
    w.takeoff(5.0, (20.0, -10.0))                      # to 5 m, then to 20 m north, 10 m west
    run(w, 25)
    assert abs(w.altitude - 5.0) < 0.3 and abs(w.estimated[0] - 20.0) < 0.5 and abs(w.estimated[1] + 10.0) < 0.5


def test_lanes_flown_in_mission_mode_as_px4_sih_flew_them():
    """24 m lanes 2.5 m apart at 5 m/s with a 1 m acceptance radius, the plan test_px4 flies on PX4 SIH: each
    lane in PX4's time (8.5-10.8 s a lane after a turn, 1.4-5.5 s a hop, measured 2026-12-23), never above
    the speed asked, slowed at every corner, close to the legs; Hold after the last waypoint."""
    from sim.mission_flight import Step
    from sim.vehicle import Vehicle

    v = Vehicle(1)
    v.arm()
    v.takeoff(10.0)
    for _ in range(2000):
        v.step(0.02)
    corners = [(0.0, 0.0), (24.0, 0.0), (24.0, 2.5), (0.0, 2.5), (0.0, 5.0), (24.0, 5.0)]
    wps = [Step(mav.MAV_CMD_NAV_WAYPOINT, (0.0, 1.0, 0.0, float("nan")), np.array(c), 10.0) for c in corners]
    v.mission.load([Step(mav.MAV_CMD_DO_CHANGE_SPEED, (1.0, 5.0, -1.0, 0.0), np.zeros(2), 0.0), *wps])
    v.request_mode(Mode.MISSION)
    t, reached, track = 0.0, {}, []
    while v.mode is Mode.MISSION and t < 120.0:
        v.step(0.02)
        t += 0.02
        track.append((*v.estimated[:2], float(np.hypot(*v.vel[:2]))))
        while v.mission.reached:
            reached[v.mission.reached.popleft()] = (t, len(track) - 1)
    assert v.mode is Mode.HOLD and sorted(reached) == list(range(7)), (v.mode, reached)
    leg = {k: reached[k + 1][0] - reached[k][0] for k in range(1, 6)}      # seq k + 1: the leg to corner k
    assert all(8.5 <= leg[k] <= 10.8 for k in (3, 5)), leg                  # the lanes after a turn
    assert all(1.4 <= leg[k] <= 5.5 for k in (2, 4)), leg                   # the hops
    p = np.array(track)
    assert p[:, 2].max() <= 5.0
    assert all(p[reached[k][1], 2] < 2.0 for k in (2, 3, 4, 5)), [p[reached[k][1], 2] for k in range(2, 6)]
    off = _off_path(p[:, :2], np.array(corners))
    assert off.max() < 1.0, off.max()


async def test_the_fleet_in_a_process_of_its_own_flies_and_stops_with_the_bridge():
    """demo's vehicles run in their own process (sim.emulator_process): a client flies them there, and they
    are gone when the context ends."""
    from sim.emulator_process import EmulatorProcess

    base = free_udp_base(2)
    async with EmulatorProcess(2, base_port=base, speed_factor=2.0) as fleet:
        proc = fleet._proc
        assert proc is not None and proc.is_alive() and proc.pid != os.getpid() and len(fleet.ports) == 2
        link = MavlinkLink(f"udpin://0.0.0.0:{base + 1}")
        await link.connect()
        assert link.state.sysid == 2
        await link.arm()
        await link.takeoff(4.0)
        for _ in range(200):
            if link.state.height > 3.5:
                break
            await asyncio.sleep(0.05)
        assert link.state.height > 3.5
    assert proc.exitcode is not None
    heard = link.state.position_wall
    await asyncio.sleep(0.5)
    assert link.state.position_wall == heard                # nothing from it any more
    await link.close()


async def test_the_fleet_process_says_why_it_cannot_start():
    from mission.errors import InputError
    from sim.emulator_process import EmulatorProcess

    with pytest.raises(InputError, match="speed-factor -1"):
        async with EmulatorProcess(2, speed_factor=-1.0):
            pass


def test_the_fleet_process_ends_when_the_bridge_is_killed(tmp_path):
    """SIGKILL leaves no cleanup to run in the bridge: the vehicles' process sees its pipe close and exits."""
    script = ("import asyncio, os, sys\n"
              "from sim.emulator_process import EmulatorProcess\n"
              "async def main():\n"
              f"    async with EmulatorProcess(1, base_port={free_udp_base(1)}) as f:\n"
              "        print(f._proc.pid, flush=True)\n"
              "        await asyncio.sleep(600)\n"
              "asyncio.run(main())\n")
    bridge = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(bridge.stdout.readline())
        os.kill(child, 0)                                   # it runs
        bridge.kill()
        bridge.wait()
        for _ in range(100):
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"the emulator process {child} outlived the killed bridge")
    finally:
        bridge.kill()


def test_emulate_puts_the_vehicles_at_a_missions_starts(tmp_path):
    """emulate --mission: the homes are the mission's start positions (the default homes are PX4's, in Zurich,
    over no mission's field), so that fly's preflight finds them inside the flight box."""
    from fleet_bridge.flight import start_homes
    from mission.config import load_mission

    mf = tmp_path / "m.toml"
    mf.write_text('preset = "ifac2022"\n')
    base = free_udp_base(3)
    p = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "emulate", "--vehicles", "3", "--mission", str(mf),
                          "--listen-base", "0", "--base-port", str(base)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        lines = [p.stdout.readline() for _ in range(3)]
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=30)
    homes = [tuple(float(v) for v in ln.split("home (")[1].rstrip(")\n").split(", ")) for ln in lines]
    for got, want in zip(homes, start_homes(load_mission(path=mf))):
        assert np.allclose(got[:2], want[:2], atol=1e-8), (got, want)
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "emulate", "--vehicles", "2", "--mission", str(mf)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "3 start positions for --vehicles 2" in r.stderr, r.stderr


async def test_a_fleets_seed_is_another_draw_of_its_estimators_errors():
    """Seed 0 (the default) draws each vehicle's estimator errors from its system id, so emulated flights repeat;
    another seed is another flight of the same vehicles, as each PX4 flight is (the probe bench flies one per
    run: with the one draw the emulator gave the chaotic probe's J(40) 0.12 every time)."""
    from sim.vehicle import Vehicle

    def errors(v: Vehicle) -> np.ndarray:
        for _ in range(500):                          # 10 s at 4 m/s
            v.estimate.step(0.02, 4.0, 30.0)
        return np.array([*v.estimate.north_east, v.estimate.local, v.estimate.global_offset])

    first = errors(Vehicle(1))
    assert np.array_equal(first, errors(Vehicle(1)))
    assert np.abs(first[:2]).max() > 0.05                       # it did wander
    other = errors(Vehicle(1, seed=3))
    assert np.abs(other - first)[:2].max() > 0.05
    assert np.array_equal(other, errors(Vehicle(1, seed=3)))
    assert np.abs(errors(Vehicle(2, seed=3)) - other)[:2].max() > 0.05    # vehicles of one fleet differ too
    async with EmulatedFleet(2, base_port=free_udp_base(2), seed=3) as fleet:
        assert np.array_equal(errors(fleet.vehicles[0].model), other)
    from fleet_bridge.memory_link import MemoryFleet

    # the in-memory fleet's seed means the same
    assert np.array_equal(errors(MemoryFleet([(47.0, 8.0, 400.0)], seed=3).vehicles[0].model), other)
