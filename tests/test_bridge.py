"""The mission manager flying emulated vehicles through real MAVLink over UDP, end to end.

The manager's fault logic is tested in virtual time on in-memory vehicles (test_manager.py);
these flights prove the real backends, the emulator and the sockets together.
"""
import asyncio
import contextlib
import csv
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil

from fleet_bridge.flight import FlyRequest, demo, fly
from fleet_bridge.rundir import read_table
from mission.config import FlightConfig, load_mission
from mission.coverage.metrics import min_separation
from sim.emulator import EmulatedFleet

from .conftest import emulate, free_udp_base

SMALL = {"name": "small", "field": {"x": [0.0, 24.0], "y": [0.0, 24.0]},
         "fleet": {"start": [[4.0, 2.0], [8.0, 2.0], [12.0, 2.0]]}, "run": {"duration": 120.0}}


def small_mission():
    return load_mission(preset="ifac2022", overrides=SMALL)


def read_ts(out):
    with open(out / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:]])


def read_sent(out) -> tuple[np.ndarray, np.ndarray]:
    """controller.csv's t and the velocity each vehicle was sent (T, N, 2; NaN where none was)."""
    c = read_table(out, "controller.csv")
    n = sum(1 for k in c if k.startswith("ux"))
    return c["t"], np.stack([np.stack([c[f"ux{i}"], c[f"uy{i}"]], 1) for i in range(1, n + 1)], 1)


def events(out):
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


def phases(out, sysid: int) -> list[str]:
    """One vehicle's lifecycle phases, in the order the run's events record them."""
    return [e["phase"] for e in events(out) if e["event"] == "phase" and e["vehicle"] == sysid]


@contextlib.contextmanager
def emulate_process(*args: str, base: int | None = None):
    """`fleet-bridge emulate --vehicles 3 ARGS` in a process of its own, as a user starts it; yields the three
    `--vehicle` options that reach it, and stops it with SIGINT at the end."""
    base = base or free_udp_base(3)
    emu = emulate(base, 3, *args)
    try:
        yield [a for i in range(3) for a in ("--vehicle", f"udpin://0.0.0.0:{base + i}")]
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(timeout=30)


def check_flight(out, fleet, m, end_fraction, settings_margin=0.0):
    head, a = read_ts(out)
    n = m.fleet.n
    assert head[-n:] == [f"z{i}" for i in range(1, n + 1)]
    ev = events(out)
    kinds = [e["event"] for e in ev]
    alt = next(e for e in ev if e["event"] == "at_altitude")["altitudes"]
    assert all(abs(z - m.fleet.z_c) <= 0.5 for z in alt)
    assert "coverage_done" in kinds, kinds
    # the filter brakes for PX4's run-on (autopilots.PX4.stop_run_on_s) at its MPC_ACC_HOR, read from each
    braking = next(e for e in ev if e["event"] == "braking")
    assert braking["value"] == {"decel": 3.0, "delay_s": 0.7} and len(braking["vehicles"]) == n, braking
    assert a[-1, 1] <= end_fraction * a[0, 1]
    z = a[:, -n:]
    assert np.nanmax(np.abs(z - m.fleet.z_c)) < 1.0                  # z_c held during coverage
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(n)], 1)
    V = np.stack([a[:, [5 + 4 * i, 6 + 4 * i]] for i in range(n)], 1)
    assert np.nanmax(np.hypot(V[..., 0], V[..., 1])) <= m.fleet.u_max + 0.05
    assert min(min_separation(p) for p in P) >= m.controller.d_ca
    for v in fleet.vehicles:
        assert v.model.landed and not v.model.armed
        assert v.model.stats.max_gap_offboard <= 0.5, v.model.stats.max_gap_offboard
    for i in range(1, n + 1):     # one tlog per vehicle, readable by pymavlink
        log = mavutil.mavlink_connection(str(out / "tlogs" / f"vehicle_{i}.tlog"))
        kinds_in_log = set()
        while (msg := log.recv_match()) is not None:
            kinds_in_log.add(msg.get_type())
        assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= kinds_in_log
    s = json.loads((out / "summary.json").read_text())
    assert s["J_final"] <= end_fraction * s["J0"]
    return a, ev


@pytest.mark.parametrize("backend", ["mavsdk", "pymavlink"])
async def test_mission_end_to_end(tmp_path, backend):
    m = small_mission()
    fleets = []
    s = FlightConfig(end_fraction=0.4, time_limit=120)
    await demo(3, tmp_path, backend, free_udp_base(3), speed_factor=3.0, mission=m, settings=s,
               on_fleet=fleets.append)
    check_flight(tmp_path, fleets[0], m, 0.4)


async def test_mission_with_loss_and_latency(tmp_path):
    m = small_mission()
    fleets = []
    await demo(3, tmp_path, "mavsdk", free_udp_base(3), speed_factor=2.0, mission=m,
               settings=FlightConfig(end_fraction=0.5, time_limit=120),
               fleet_options={"loss": 0.1, "latency": 0.1}, on_fleet=fleets.append)
    check_flight(tmp_path, fleets[0], m, 0.5)
    assert all(v.stats.dropped_in > 0 for v in fleets[0].vehicles)


async def test_a_failsafe_the_bridges_own_stall_caused_is_blamed_on_the_bridge(tmp_path):
    """The bridge's loop held up 3 s in coverage (a blocking call, an overloaded companion computer): the
    emulated PX4s lose their setpoints and take their offboard-loss failsafe. The failsafe shows a heartbeat
    after the stall, when the ticks run again, and it is still the bridge's stall that caused it."""
    async def block(mgr):
        while mgr.ticks < 40:                  # 2 s into coverage
            await asyncio.sleep(0.05)
        time.sleep(3.0)  # noqa: ASYNC251 - the stall itself

    tasks = []
    await demo(3, tmp_path, "pymavlink", free_udp_base(3), speed_factor=2.0, mission=small_mission(),
               settings=FlightConfig(end_fraction=0.1, time_limit=60),
               on_manager=lambda mgr: tasks.append(asyncio.create_task(block(mgr))))
    await tasks[0]
    fs = [e for e in events(tmp_path) if e["event"] == "autopilot_failsafe"]
    assert sorted(e["vehicle"] for e in fs) == [1, 2, 3]
    assert all(e["bridge_stall"] and "bridge stall of 3." in e["detail"] for e in fs), fs


def test_sigint_lands_everyone_and_keeps_the_run(tmp_path):
    out = tmp_path / "run"
    base = free_udp_base(3)
    p = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "demo", "--out", str(out),
                          "--base-port", str(base), "--backend", "pymavlink", "--speed-factor", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    while time.time() < deadline:
        if (out / "timeseries.csv").exists() and len((out / "timeseries.csv").read_text().splitlines()) > 100:
            break
        time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    _stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 4, stderr[-2000:]                 # not completed: aborted by the operator
    assert "outcome aborted" in stderr
    ev = events(out)
    kinds = [e["event"] for e in ev]
    assert "abort" in kinds and kinds[-1] == "end"
    landed = next(e for e in ev if e["event"] == "landed")["vehicles"]
    assert all(not v["armed"] and v["alt"] < 0.3 for v in landed.values())
    _, a = read_ts(out)
    assert len(a) > 100
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is False and s["outcome"] == "aborted" and s["ticks"] == len(a)


async def test_fly_dry_run_connects_and_streams_nothing(tmp_path):
    m = small_mission()
    base = free_udp_base(3)
    from mission.frames import FieldFrame
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    homes = [tuple(float(v) for v in frame.to_geodetic(x, y, 0.0)) for x, y in m.fleet.start]
    async with EmulatedFleet(3, base_port=base, homes=homes, speed_factor=2.0) as fleet:
        res = await fly(FlyRequest(m, [f"udpin://0.0.0.0:{base + i}" for i in range(3)], tmp_path, "mavsdk",
                                   dry_run=True, accept_risk=True))
        assert all(r["ok"] for r in res["preflight"]), res
        checks = {r["check"]: r["detail"] for r in res["preflight"]}
        assert checks["vehicle 2 COM_OBL_RC_ACT"].startswith("0; RISK") and checks["vehicle 1 COM_OF_LOSS_T"] == "1"
        assert checks["vehicle 3 GF_ACTION"] == "2" and checks["vehicle 1 MPC_XY_VEL_MAX"] == "12"
        assert all(v.model.stats.count == 0 and not v.model.armed for v in fleet.vehicles)


async def test_tlogs_stay_with_their_link_when_ids_come_in_another_order(tmp_path):
    m = small_mission()
    base = free_udp_base(3)
    from fleet_bridge.flight import start_homes
    async with EmulatedFleet(3, base_port=base, homes=start_homes(m), speed_factor=2.0, sysids=[2, 1, 3]):
        await fly(FlyRequest(m, [f"udpin://0.0.0.0:{base + i}" for i in range(3)], tmp_path, "pymavlink",
                             dry_run=True, accept_risk=True))
    seen = {}
    for k in (1, 2, 3):
        log = mavutil.mavlink_connection(str(tmp_path / "tlogs" / f"vehicle_{k}.tlog"))
        ids = set()
        while (msg := log.recv_match()) is not None:
            ids.add(msg.get_srcSystem())
        seen[k] = ids
    assert seen == {1: {2}, 2: {1}, 3: {3}}                     # nothing renamed onto another link's file
    named = {e["file"]: e["sysid"] for e in events(tmp_path) if e["event"] == "tlog"}
    assert named == {"tlogs/vehicle_1.tlog": 2, "tlogs/vehicle_2.tlog": 1, "tlogs/vehicle_3.tlog": 3}


class Wire:
    """What pymavlink packs goes to one UDP port on loopback."""

    def __init__(self, port: int):
        import socket
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port = port

    def write(self, buf):
        self.sock.sendto(bytes(buf), ("127.0.0.1", self.port))


async def spoof_vehicle_1(fleet, port: int, count: int, after_s: float = 0.0) -> None:
    """Once vehicle 1 is in OFFBOARD (and after_s more), a second sender on ``port`` claims to be it, unsigned:
    ``count`` far positions 10,000 s ahead of its clock, each with a heartbeat saying LAND."""
    import asyncio

    from pymavlink.dialects.v20 import common as mav

    while fleet.vehicles[0].model.mode.name != "OFFBOARD":
        await asyncio.sleep(0.1)
    await asyncio.sleep(after_s)
    wire = Wire(port)
    enc = mav.MAVLink(wire, srcSystem=1, srcComponent=1)
    for k in range(count):
        enc.global_position_int_send(10_000_000 + 50 * k, 0, 0, 500_000, 10_000, 0, 0, 0, 0)
        enc.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 129, (4 << 16) | (6 << 24), 4)
        await asyncio.sleep(0.05)
    wire.sock.close()


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_a_spoofer_on_the_bridges_port_steers_nothing(tmp_path, backend):
    """A second sender on the bridge's port claims vehicle 1: a far position 10,000 s ahead, and LAND mode.

    Before: the mission clock jumped to t = 9,967 s, time_limit fired and the run said completed."""
    import asyncio

    m = small_mission()
    base = free_udp_base(3)
    tasks = []

    def start(fleet):
        tasks.append(asyncio.get_running_loop().create_task(spoof_vehicle_1(fleet, base, 60, after_s=1.0)))

    fleets = []
    s = await demo(3, tmp_path, backend, base, speed_factor=2.0, mission=m,
                   settings=FlightConfig(end_fraction=0.0, time_limit=20.0),
                   on_fleet=lambda f: (fleets.append(f), start(f)))
    await asyncio.gather(*tasks)
    ev = events(tmp_path)
    kinds = [e["event"] for e in ev]
    limit = next(e for e in ev if e["event"] == "time_limit")
    assert 20.0 <= limit["t"] <= 21.0 and s["t_final"] <= 21.0     # the mission clock did not jump
    if backend == "pymavlink":     # the autopilot's address is pinned: the spoofer is dropped and reported
        assert s["outcome"] == "completed" and "untrusted_sender" in kinds, kinds
    else:                          # MAVSDK merges senders by system id: only the clock check protects here,
        assert "position_rejected" in kinds, kinds    # the spoofed heartbeat's mode is believed (README: security)
    if backend == "pymavlink":
        for v in fleets[0].vehicles:                               # LAND went to the real vehicles
            assert v.model.landed and not v.model.armed
    else:       # vehicle 1 was handed over on the false mode; its own offboard-loss failsafe (RTL) has it
        assert fleets[0].vehicles[0].model.mode.name in ("RTL", "HOLD") or fleets[0].vehicles[0].model.landed
        for v in fleets[0].vehicles[1:]:
            assert v.model.landed and not v.model.armed


def test_fly_refuses_risky_autopilot_settings_unless_accepted_or_fixed(tmp_path):
    """PX4's default COM_OBL_RC_ACT = 0 leaves a vehicle whose offboard link is lost to the RC modes: `fly`
    reports and refuses it (exit 3); `--accept-risk` flies with it reported; `--set-params` writes the
    recommended value on each autopilot and reads it back, after which a plain `fly` passes."""
    m = tmp_path / "m.toml"
    m.write_text('preset = "ifac2022"\n')
    with emulate_process("--home", "44.590556,7.491717,0", "--spacing", "2.5") as vehicles:
        refused = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", str(m), *vehicles, "--backend",
                                  "pymavlink", "--dry-run", "--out", str(tmp_path / "a")],
                                 capture_output=True, text=True, timeout=90)
        accepted = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", str(m), *vehicles, "--backend",
                                   "pymavlink", "--dry-run", "--accept-risk", "--out", str(tmp_path / "b")],
                                  capture_output=True, text=True, timeout=90)
        fixed, after = (subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", str(m), *vehicles, "--backend",
                                        "pymavlink", "--dry-run", *flag, "--out", str(tmp_path / d)],
                                       capture_output=True, text=True, timeout=90)
                        for flag, d in ((["--set-params"], "c"), ([], "d")))
    assert refused.returncode == 3, refused.stdout + refused.stderr
    assert "FAIL vehicle 1 COM_OBL_RC_ACT: 0; RISK: a lost offboard link" in refused.stdout
    assert "fly --accept-risk" in refused.stdout
    assert accepted.returncode == 0, accepted.stdout + accepted.stderr
    assert "ok   vehicle 1 COM_OBL_RC_ACT: 0; RISK" in accepted.stdout and "accepted with --accept-risk" in accepted.stdout
    # one verdict line each, and an outcome in the run directory that says what happened
    assert "preflight: " in refused.stdout and "FAILED: vehicle 1 COM_OBL_RC_ACT" in refused.stdout
    assert "risks accepted (--accept-risk): vehicle 1 COM_OBL_RC_ACT" in accepted.stdout
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("a", "b"))
    assert a["outcome"] == "refused" and a["completed"] is False and a["preflight_ok"] is False
    assert b["outcome"] == "dry_run" and b["completed"] is False and b["preflight_ok"] is True
    assert fixed.returncode == 0, fixed.stdout + fixed.stderr
    for k in (1, 2, 3):
        assert f"ok   vehicle {k} COM_OBL_RC_ACT: 4 (set by --set-params, was 0: Land" in fixed.stdout, fixed.stdout
    assert "written by --set-params: vehicle 1 COM_OBL_RC_ACT" in fixed.stdout and "RISK" not in fixed.stdout
    written = [e for e in events(tmp_path / "c") if e["event"] == "param_set"]
    assert sorted(e["vehicle"] for e in written) == [1, 2, 3] and all(e["value"] == 4 for e in written)
    assert after.returncode == 0 and "ok   vehicle 2 COM_OBL_RC_ACT: 4" in after.stdout    # kept on board


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_losing_every_link_ends_the_run_within_seconds(tmp_path, backend):
    """The emulator dies mid-coverage (every socket closed): the run ends a few seconds later as
    vehicles_lost, with where each vehicle was last seen, not after one command timeout per vehicle in turn."""
    import asyncio
    import time

    m = small_mission()
    base = free_udp_base(3)
    died = {}

    def kill_later(fleet):
        async def kill():
            while fleet.vehicles[0].model.mode.name != "OFFBOARD":
                await asyncio.sleep(0.1)
            await asyncio.sleep(2.0)
            await fleet.stop()
            died["wall"] = time.time()
        asyncio.get_running_loop().create_task(kill())

    s = await demo(3, tmp_path, backend, base, speed_factor=2.0, mission=m,
                   settings=FlightConfig(end_fraction=0.0, time_limit=60.0), on_fleet=kill_later)
    assert s["outcome"] == "vehicles_lost" and s["completed"] is False
    ev = events(tmp_path)
    # silent after 1.5 s, then one land attempt to every vehicle at once (2.0 s and 4.6-5.6 s to the end on an
    # idle machine, 8.2 s with four processes on two cores): the attempts fail together, not one timeout
    # (3 x 0.5 s) after another
    lost_at = [e["wall"] for e in ev if e["event"] == "phase" and e["phase"] == "lost"]
    failed_at = [e["wall"] for e in ev if e["event"] == "link_error" and ("command 21 not acknowledged" in e["error"]
                                                                          or "land failed" in e["error"])]
    end_at = next(e["wall"] for e in ev if e["event"] == "end")
    assert len(lost_at) == 3 and max(lost_at) - died["wall"] < 5.0, (lost_at, died)
    assert len(failed_at) == 3 and max(failed_at) - min(failed_at) < 1.0, failed_at
    assert end_at - died["wall"] < 15.0, f"{end_at - died['wall']:.1f} s from the loss to the end"
    lost = next(e for e in ev if e["event"] == "lost")["vehicles"]
    assert set(lost) == {"1", "2", "3"} and all(v["armed"] and v["alt"] > 5 for v in lost.values())
    assert sum(e["event"] == "vehicle_out" for e in ev) == 3


def test_a_pilot_who_takes_over_during_take_off_keeps_the_vehicle(tmp_path):
    """The lifecycle issue's report, as a user runs it: `emulate --rc-takeover-at 1:15` (vehicle 1 climbing,
    just up, or just into coverage) and `fly` of a 20 x 20 m, 40 s mission. Vehicle 1 is the pilot's from then on: still armed and
    airborne in Position at the end, never told to land; the others fly and land; the mission completes and
    the last line says where vehicle 1 is."""
    m = tmp_path / "m.toml"
    m.write_text('preset = "ifac2022"\nname = "small"\n[field]\nx = [0.0, 20.0]\ny = [0.0, 20.0]\n'
                 '[fleet]\nstart = [[4.0, 2.0], [8.0, 2.0], [12.0, 2.0]]\n[run]\nduration = 40.0\n')
    stats = tmp_path / "stats.json"
    # the bridge waits for its vehicles (started first), so the emulator's clock starts when the bridge can
    # fly: an arming at vehicle time 16 s, after the switch, on a loaded machine whose bridge started slowly
    # after the emulator (a fresh clone, 2026-12-22) made the switch one on the ground
    base = free_udp_base(3)
    vehicles = [a for i in range(3) for a in ("--vehicle", f"udpin://0.0.0.0:{base + i}")]
    fly = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "fly", str(m), *vehicles, "--backend",
                            "pymavlink", "--accept-risk", "--no-status", "--out", str(tmp_path / "run")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with emulate_process("--mission", str(m), "--speed-factor", "2", "--rc-takeover-at", "1:15",
                             "--stats-json", str(stats), base=base):
            out, err = fly.communicate(timeout=240)
    finally:
        fly.kill()
    assert fly.returncode == 0, out + err
    last = out.strip().splitlines()[-1]
    assert last.startswith("outcome completed") and "vehicle 1 pilot" in last, last
    ev = events(tmp_path / "run")
    take = [e for e in ev if e["event"] == "pilot_takeover"]
    assert len(take) == 1 and take[0]["vehicle"] == 1 and take[0]["mode"] == "POSCTL"
    assert 1 not in next(e for e in ev if e["event"] == "ending")["vehicles"]
    # at 2x the switch at vehicle time 15 s comes during the climb, just after it or in the first seconds of
    # coverage, as the bridge's preflight is quick or slow: the CLI can only
    # time it. Each phase is held deterministically by test_manager's in-climb, in-coverage and landing cases
    ph = phases(tmp_path / "run", 1)
    assert ph[-1] == "pilot" and ph[-2] in ("taking_off", "at_altitude", "in_coverage"), ph
    v = {x["sysid"]: x for x in json.loads(stats.read_text())["vehicles"]}
    assert v[1]["armed"] and v[1]["mode"] == "POSCTL" and v[1]["altitude"] > 1.0, v[1]
    assert not v[2]["armed"] and not v[3]["armed"]
