"""The bridge and the emulator against the real PX4 SITL (SIH physics), in real time.

Skipped unless FLEET_BRIDGE_PX4_SITL names a PX4 SITL tree or its .tar.gz
(.ci/run points it at the shared package). Three instances start for
each test (about 5 s), at the small mission's start positions; the
conformance session runs against PX4 and the emulator at the same time.
"""
import asyncio
import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from fleet_bridge.flight import FlyRequest, fly, start_homes
from fleet_bridge.px4_sitl import Px4Fleet, api_url
from mission.config import FlightConfig, load_mission
from mission.coverage.metrics import min_separation
from sim.emulator import EmulatedFleet

from . import conformance
from .conftest import SITL_WORKER, free_udp_base
from .groundtruth import truth_heights
from .pilot import InMode, Pilot
from .relay import LinkRelay
from .test_bridge import SMALL, events, phases, read_ts

PACKAGE = os.environ.get("FLEET_BRIDGE_PX4_SITL", "")
pytestmark = [
    pytest.mark.skipif(not PACKAGE or not Path(PACKAGE).exists(),
                       reason="no PX4 SITL package: set FLEET_BRIDGE_PX4_SITL to a PX4 SITL tree or its .tar.gz"),
    SITL_WORKER,
]


def small_mission():
    return load_mission(preset="ifac2022", overrides=SMALL)


def test_px4_sitl_command_runs_instances_and_leaves_nothing_behind(tmp_path):
    work = tmp_path / "work"
    p = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "px4-sitl", "--vehicles", "2", "--package",
                          PACKAGE, "--workdir", str(work)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [p.stdout.readline() for _ in range(3)]
        assert "udpin://0.0.0.0:14541" in lines[1] and "running" in lines[2], lines
        conn = mavutil.mavlink_connection("udpin:0.0.0.0:14540")
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        conn.close()
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "shut down" in out
    left = [c for c in Path("/proc").glob("[0-9]*/cmdline") if str(work) in _read(c)]
    assert not left, left
    assert (work / "instance_1" / "px4.log").exists()


def _read(path: Path) -> str:
    try:
        return path.read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:        # the process ended meanwhile
        return ""


@pytest.fixture
def px4(tmp_path):
    """Fresh instances for each test: after a landing PX4 SIH refuses to arm again for a while
    ("GPS Vertical Pos Drift too high"), which the preflight gate rightly reports."""
    with Px4Fleet(PACKAGE, start_homes(small_mission()), tmp_path / "px4") as fleet:
        yield fleet
    assert not fleet.procs


def assert_down(landed: dict, work: Path) -> None:
    """Every vehicle of a ``landed`` event disarmed on the ground it took off from, by SIH's own ground truth in
    the ULog PX4 wrote into ``work`` (logged from arming to disarming). The height the bridge read as it
    disarmed is SIH's estimate, which wanders on its own: in 20 landings of test_px4_flies_the_mission
    (2026-12-24) it read -1.19..+0.01 m (two CI runs: -1.17 and -1.16 m), with the truth 0.00-0.07 m off the
    ground each time; the bound below only catches a height that is not from the ground at all (z_c, the
    moving home)."""
    for k, v in landed.items():
        assert not v["armed"], landed
        _, h = truth_heights(sorted((work / f"instance_{int(k) - 1}").glob("log/*/*.ulg"))[-1])
        flew, down = float(h.max()), float(h[-1])
        assert flew > 5.0 and abs(down) < 0.2, (k, v, {"flew_m": flew, "down_m": down})
        assert abs(v["alt"]) < 2.0, (k, v)


async def _beside_px4(px4, session, tolerances, table) -> tuple[dict, dict]:
    """The same scripted session against PX4 instance 0 and an emulated vehicle at its home, at the same time;
    the comparison table is written to ``table`` and every row must hold."""
    base = free_udp_base(1)

    async def emulated():
        async with EmulatedFleet(1, base_port=base, homes=[px4.homes[0]]):
            return await session(f"udpin://0.0.0.0:{base}")
    real, emu = await asyncio.gather(session(api_url(0)), emulated())
    rows = conformance.compare(emu, real, tolerances)
    table.write_text(conformance.table(rows))
    table.with_suffix(".json").write_text(json.dumps({"px4": real, "emulator": emu}))
    bad = [r for r in rows if not r["ok"]]
    assert not bad, f"{conformance.table(bad)}\nPX4's modes {real.get('modes')}, texts {real.get('texts')}"
    return real, emu


async def test_emulator_holds_to_px4_in_the_same_scripted_session(px4, tmp_path):
    real, _ = await _beside_px4(px4, conformance.session, conformance.TOLERANCES, tmp_path / "conformance.md")
    # PX4's own offboard-loss failsafe: COM_OBL_RC_ACT = 0 (Position) without RC means RTL
    assert real["COM_OBL_RC_ACT"] == 0 and real["failsafe_mode"] == "RTL"


async def test_the_emulators_geofence_holds_to_px4s(px4, tmp_path):
    """Fence upload, read-back and a breach east at 3 m/s in offboard: PX4 (GF_ACTION 2) holds about 3 m past
    the fence and says so; the emulator must do the same."""
    real, _ = await _beside_px4(px4, conformance.fence_session, conformance.FENCE_TOLERANCES,
                                tmp_path / "fence_conformance.md")
    assert real["breach_mode"] == "HOLD" and real["geofence_said"] and real["fence_read_back"]


async def test_preflight_reads_the_real_parameters(px4, tmp_path):
    m = small_mission()
    res = await fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path, "pymavlink", dry_run=True,
                               accept_risk=True))
    checks = {r["check"]: r for r in res["preflight"]}
    assert all(r["ok"] for r in res["preflight"]), res["preflight"]
    assert checks["vehicle 1 COM_OBL_RC_ACT"]["detail"].startswith("0; RISK")       # PX4's default, reported
    assert checks["vehicle 2 GF_ACTION"]["detail"] == "2" and checks["vehicle 3 COM_LOW_BAT_ACT"]["detail"] == "3"
    assert checks["vehicle 3 COM_OF_LOSS_T"]["detail"] == "1"
    assert checks["vehicle 2 pre-arm checks"]["ok"]
    # fly --set-params: the risky default written on each PX4 and read back, the gate passes without accepting
    res = await fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path / "set", "pymavlink", dry_run=True,
                               set_params=True))
    checks = {r["check"]: r for r in res["preflight"]}
    assert all(r["ok"] for r in res["preflight"]), res["preflight"]
    for k in (1, 2, 3):
        assert checks[f"vehicle {k} COM_OBL_RC_ACT"]["detail"].startswith("4 (set by --set-params, was 0")
    res = await fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path / "again", "pymavlink", dry_run=True))
    assert {r["check"]: r for r in res["preflight"]}["vehicle 2 COM_OBL_RC_ACT"]["detail"] == "4"


async def _operator_switches_to_hold(sysid: int, run: Path, after_s: float) -> None:
    """A second MAVLink sender (a ground station on PX4's GCS port) puts one vehicle in HOLD mid-mission:
    ``after_s`` into its coverage. (At a fixed 35 s from the start it once came while a slow take-off had the
    vehicle still entering offboard, and the bridge's offboard retry took it back: see the session note.)"""
    log = run / "events.jsonl"

    def covering() -> bool:
        for line in log.read_text().splitlines() if log.exists() else []:
            with contextlib.suppress(ValueError):           # a line being written
                e = json.loads(line)
                if e.get("event") == "phase" and e.get("vehicle") == sysid and e.get("phase") == "in_coverage":
                    return True
        return False
    end = time.monotonic() + 120
    while not covering() and time.monotonic() < end:
        await asyncio.sleep(0.2)
    await asyncio.sleep(after_s)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + sysid - 1}", source_system=200)
    for _ in range(3):
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
        await asyncio.sleep(0.3)
    gcs.close()


@pytest.mark.parametrize("backend", ["mavsdk", "pymavlink"])
async def test_px4_flies_the_mission(px4, tmp_path, backend):
    """Both backends fly PX4; with pymavlink a ground station also takes vehicle 3 mid-mission."""
    m = small_mission()
    takeover = asyncio.get_running_loop().create_task(_operator_switches_to_hold(3, tmp_path, 5.0)) \
        if backend == "pymavlink" else None
    s = await fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path, backend,
                             settings=FlightConfig(end_fraction=0.0, time_limit=25.0), accept_risk=True))
    if takeover is not None:
        await takeover
        fs = [e for e in events(tmp_path) if e["event"] == "autopilot_failsafe"]
        assert len(fs) == 1 and fs[0]["vehicle"] == 3 and fs[0]["mode"] == "HOLD", fs
        ending = next(e for e in events(tmp_path) if e["event"] == "ending")
        assert 3 not in ending["vehicles"]                 # not sent to land: it stays where the operator put it
    fence = next(e for e in events(tmp_path) if e["event"] == "fence")      # PX4 keeps the flight box too
    braking = next(e for e in events(tmp_path) if e["event"] == "braking")   # MPC_ACC_HOR read, the run-on added
    assert braking["value"] == {"decel": 3.0, "delay_s": 0.7}, braking
    assert len(fence["report"]) == 3 and all(r["ok"] for r in fence["report"]), fence
    kinds = [e["event"] for e in events(tmp_path)]
    for k in ("preflight", "fence", "arming", "takeoff", "at_altitude", "offboard", "coverage_start", "time_limit",
              "ending", "landed", "end"):
        assert k in kinds, kinds
    assert kinds.count("vehicle_out") == (1 if takeover is not None else 0)
    landed = next(e for e in events(tmp_path) if e["event"] == "landed")["vehicles"]
    assert len(landed) == (2 if takeover is not None else 3)
    assert_down(landed, tmp_path / "px4")
    _, a = read_ts(tmp_path)
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
    assert min(min_separation(p) for p in P) >= m.controller.d_ca
    dz = np.abs(a[:, -3:] - m.fleet.z_c)
    # z_c held within the observing gate (0.5 m) for most ticks: PX4 SIH dips up to about 2 m entering
    # offboard and its altitude estimate wanders (median 0.1-0.4 m seen, more on a loaded machine)
    assert np.nanmedian(dz) < 0.5 and np.nanpercentile(dz, 90) < 1.5 and np.nanmax(dz) < 3.0
    assert s["J_final_fraction"] < 0.8 and s["max_speed"] <= m.fleet.u_max + 0.3
    for f in ("mission.toml", "summary.json", "timeseries.csv", "controller.csv", "events.jsonl", "field.npz",
              "psi/psi0.npy", "psi/index.csv", "tlogs/vehicle_1.tlog", "tlogs/vehicle_3.tlog"):
        assert (tmp_path / f).exists(), f


async def test_pilots_take_px4_vehicles_at_take_off_in_coverage_and_landing(px4, tmp_path):
    """Three pilots on PX4's GCS ports, sticks centred from the start as a real RC: vehicle 1 switched to
    Position at 4 m of its climb, vehicle 2 after 8 s of coverage, vehicle 3 on its way down. Each stays the
    pilot's: armed, airborne and in Position at the end, never switched again by the bridge; the mission is
    completed (every vehicle in safe hands)."""
    m = small_mission()
    pilots = [Pilot(0, InMode("TAKEOFF", above=4.0)), Pilot(1, InMode("OFFBOARD", for_s=8.0)),
              Pilot(2, InMode("LAND", below=m.fleet.z_c - 1.5))]
    with contextlib.ExitStack() as stack:
        for p in pilots:
            stack.enter_context(p)
        s = await fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path, "pymavlink",
                                 settings=FlightConfig(end_fraction=0.0, time_limit=25.0), accept_risk=True))
        await asyncio.sleep(2.0)
        for p in pilots:
            assert p.took is not None, p.seen
            assert p.seen.armed and p.seen.mode == "POSCTL" and p.seen.height > 2.0, (p.sysid, p.seen)
            assert set(p.modes_since(p.took + 1.0)) <= {"POSCTL"}, (p.sysid, p.seen.modes)
    ev = events(tmp_path)
    take = {e["vehicle"]: e for e in ev if e["event"] == "pilot_takeover"}
    assert sorted(take) == [1, 2, 3] and all(e["mode"] == "POSCTL" for e in take.values())
    assert phases(tmp_path, 1)[-2:] == ["taking_off", "pilot"]
    assert phases(tmp_path, 2)[-2:] == ["in_coverage", "pilot"]
    assert phases(tmp_path, 3)[-2:] == ["landing", "pilot"]
    assert s["outcome"] == "completed", s


async def test_faults_injected_into_px4(px4, tmp_path):
    """Mid-coverage, one fault per vehicle on the real autopilot: vehicle 1's setpoint sends start failing
    (6 s in), vehicle 2's link fades out both ways for 3 s (10 s in), vehicle 3 loses its GPS (14 s in).

    PX4 SIH does not act on MAV_CMD_INJECT_FAILURE for the GPS (no acknowledgement, the fix stays 3-D:
    tried with SYS_FAILURE_EN 1 and with its `failure gps off` shell command), so the GPS is lost through
    SIH's own simulator parameter: SIM_GPS_USED 0 satellites. PX4 then dead-reckons on and lands by itself
    5.6 s later (measured); the bridge lands it at once. The offboard-loss failsafe takes vehicles 1 and 2
    (RTL: no RC). The mission clock runs on although the reference vehicle changes twice."""
    m = small_mission()
    bridge2 = free_udp_base(1)
    sends_fail: list[float] = []

    def faults(mgr):
        ln = mgr.fleet[0].link
        real = ln._send

        def send(target):
            if sends_fail and time.time() > sends_fail[0]:
                raise OSError("injected: setpoint send failed")
            real(target)
        ln._send = send

    async def inject(gcs: Pilot, relay: LinkRelay):
        while "OFFBOARD" not in [md for _, md in gcs.seen.modes]:
            await asyncio.sleep(0.2)
        await asyncio.sleep(6.0)
        sends_fail.append(time.time())
        await asyncio.sleep(4.0)
        relay.drop(3.0)
        await asyncio.sleep(4.0)
        gcs.gps_lost.append(time.time())
        await gcs.param("SIM_GPS_USED", 0)
    with Pilot(2, sticks=False) as gcs, LinkRelay(14541, bridge2) as relay:
        task = asyncio.get_running_loop().create_task(inject(gcs, relay))
        s = await fly(FlyRequest(m, [api_url(0), f"udpin://0.0.0.0:{bridge2}", api_url(2)], tmp_path, "pymavlink",
                                 settings=FlightConfig(end_fraction=0.0, time_limit=40.0), accept_risk=True),
                      on_manager=faults)
        await task
    ev = events(tmp_path)
    by = {k: [e for e in ev if e.get("vehicle") == k] for k in (1, 2, 3)}
    # 1: the stream's failures reported (rate-limited), PX4's offboard-loss failsafe has it
    assert 1 <= len([e for e in by[1] if e["event"] == "stream_fault"]) <= 4
    fs = next(e for e in by[1] if e["event"] == "autopilot_failsafe")
    assert fs["mode"] == "RTL" and not fs["bridge_stall"], fs
    assert phases(tmp_path, 1)[-2:] == ["in_coverage", "failsafe"]
    # 2: lost, then back in its failsafe's hands (the bridge's blind Land may reach it once the link is back)
    back = next(e for e in by[2] if e["event"] == "vehicle_back")
    assert back["mode"] in ("RTL", "LAND") and relay.dropped > 0, back
    assert phases(tmp_path, 2)[-3:] == ["in_coverage", "lost", "failsafe"]
    # 3: out on the GPS loss within about a second, landed by the bridge; PX4 confirms it is landing
    out3 = next(e for e in by[3] if e["event"] == "vehicle_out")
    assert "GPS lost" in out3["reason"] and out3["wall"] - gcs.gps_lost[0] < 4.0, out3
    assert phases(tmp_path, 3)[-2:] in (["out", "landing"], ["landing", "landed"]), phases(tmp_path, 3)
    assert "LAND" in gcs.modes_since(gcs.gps_lost[0])
    # nobody flew the coverage to its end: incomplete, and said so; the mission clock never went back
    assert "no_vehicles" in [e["event"] for e in ev] and s["outcome"] == "incomplete"
    t = [e["t"] for e in ev if "t" in e]
    assert all(b >= a - 0.06 for a, b in itertools.pairwise(t)), t


async def test_lanes_flown_as_px4_missions_beside_the_emulator(px4, tmp_path):
    """plan.execution = "mission": each vehicle's survey lanes uploaded to PX4 and flown in AUTO.MISSION, the
    bridge streaming nothing meanwhile and covering from the positions reported; then offboard. PX4 is flown
    through MAVSDK (its MissionRaw plugin), the emulator through pymavlink's mission protocol, so both backends'
    missions fly in one run. The same mission against the emulator at the same homes, at the same time: both
    fly all their lanes, the emulator in PX4's time (it flies PX4's own trajectory, mission.vehicle.waypoints:
    8.5-10.8 s a lane on PX4, 8.2-9.7 emulated); PX4's switch to Hold when its mission is finished is not taken
    for a failsafe."""
    m = load_mission(preset="ifac2022", overrides={**SMALL, "plan": {"planner": "survey", "execution": "mission"}})
    base = free_udp_base(3)
    settings = FlightConfig(end_fraction=0.0, time_limit=60.0)

    async def emulated():
        async with EmulatedFleet(3, base_port=base, homes=px4.homes, speed_factor=1.0):
            return await fly(FlyRequest(m, [f"udpin://0.0.0.0:{base + i}" for i in range(3)], tmp_path / "emu",
                                        "pymavlink", settings=settings, accept_risk=True))
    real, emu = await asyncio.gather(
        fly(FlyRequest(m, [api_url(i) for i in range(3)], tmp_path / "px4", "mavsdk", settings=settings,
                       accept_risk=True)), emulated())
    flown = {}
    for name, out in (("px4", tmp_path / "px4"), ("emu", tmp_path / "emu")):
        ev = events(out)
        kinds = [e["event"] for e in ev]
        up = next(e for e in ev if e["event"] == "mission_upload")
        assert len(up["report"]) == 3 and all(r["ok"] for r in up["report"]), (name, up)
        assert kinds.index("mission_upload") < kinds.index("arming") < kinds.index("mission_start"), name
        start = {e["event"]: e["wall"] for e in ev if e["event"] in ("mission_start", "coverage_start")}
        # counted from the moment the missions fly off (PX4's camera start, unanswered, once took 2 s of lanes)
        assert start["coverage_start"] - start["mission_start"] < 0.5, (name, start)
        taken = [e for e in ev if e["event"] in ("pilot_takeover", "autopilot_failsafe", "vehicle_out")]
        assert not taken, (name, [{k: e.get(k) for k in ("t", "event", "vehicle", "phase", "reason")} for e in taken])
        flown[name] = next(e for e in ev if e["event"] == "lanes_flown")["t"]
        _, a = read_ts(out)
        P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
        assert min(min_separation(p) for p in P) >= m.controller.d_ca, name
        landed = next(e for e in ev if e["event"] == "landed")["vehicles"]
        if name == "px4":
            assert_down(landed, out)
        else:           # the emulator's height estimate does not wander on the ground
            assert all(not v["armed"] and abs(v["alt"]) < 0.3 for v in landed.values()), (name, landed)
    (tmp_path / "flown.json").write_text(json.dumps(flown))
    assert real["J_final_fraction"] < 0.5 and emu["J_final_fraction"] < 0.5
    # PX4's own flights of this plan took 48.7-55.2 s (its turns through the 1 m acceptance radius differ from
    # flight to flight: a hop 1.4-5.5 s); the emulator 47.2 s
    assert abs(flown["px4"] - flown["emu"]) <= 0.2 * flown["px4"], flown
