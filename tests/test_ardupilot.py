"""The bridge against the real ArduCopter SITL (its built-in physics), GUIDED mode, pymavlink.

Skipped unless FLEET_BRIDGE_ARDUPILOT_SITL names an ArduCopter SITL tree or its .tar.gz (.ci/run points it at
the shared package). The instances boot at 10x until their EKF uses GPS, then fly at the speed a test asks.
"""
import asyncio
import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from fleet_bridge.ardupilot_sitl import ArduCopterFleet
from fleet_bridge.flight import FlyRequest, fly, start_homes
from fleet_bridge.link import LinkError
from fleet_bridge.mavlink_link import MavlinkLink
from fleet_bridge.mavsdk_link import MavsdkLink
from fleet_bridge.px4_sitl import Px4Fleet
from fleet_bridge.replay import replay
from mission.config import FlightConfig, load_mission
from mission.coverage.metrics import min_separation

from .conftest import SITL_WORKER
from .relay import LinkRelay
from .test_bridge import SMALL, events, phases, read_ts
from .test_px4 import _read

PACKAGE = os.environ.get("FLEET_BRIDGE_ARDUPILOT_SITL", "")
PX4_PACKAGE = os.environ.get("FLEET_BRIDGE_PX4_SITL", "")
pytestmark = pytest.mark.skipif(not PACKAGE or not Path(PACKAGE).exists(),
                                reason="no ArduCopter SITL package: set FLEET_BRIDGE_ARDUPILOT_SITL to its tree or "
                                       ".tar.gz")
M = mavutil.mavlink
API, GCS = 15540, 15570     # off PX4's ports unless a test says otherwise
AUTO, GUIDED, LOITER = 3, 4, 5


def small_mission(seconds: float):
    return load_mission(preset="ifac2022", overrides={**SMALL, "run": {"duration": seconds}})


def urls(n: int, base: int = API) -> list[str]:
    return [f"udpin://127.0.0.1:{base + i}" for i in range(n)]


class ArduPilot:
    """A pilot on an ArduCopter SITL vehicle's second MAVLink port: holds the sticks centred
    (RC_CHANNELS_OVERRIDE, as a ground station's joystick does; throttle at mid holds the height in LOITER)
    and switches to LOITER when ``take_when(height)`` first holds."""

    def __init__(self, port: int, sysid: int, take_when):
        # ArduCopter takes RC overrides only from SYSID_MYGCS (255), as from Mission Planner's joystick
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=191)
        self.sysid, self.take_when = sysid, take_when
        self.took: float | None = None
        self.modes: list[int] = []
        self.height = float("nan")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    def _run(self) -> None:
        beat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - beat > 1.0:
                self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self.conn.mav.command_long_send(self.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000, 0, 0, 0, 0, 0)
                beat = now
            if self.took is not None:
                self.conn.mav.rc_channels_override_send(self.sysid, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                if not self.modes or self.modes[-1] != m.custom_mode:
                    self.modes.append(m.custom_mode)
            elif m.get_type() == "GLOBAL_POSITION_INT":
                self.height = m.relative_alt / 1000.0
                if self.took is None and self.take_when(self.height):
                    self.took = time.monotonic()
                    for _ in range(5):        # sticks centred first, then the switch
                        self.conn.mav.rc_channels_override_send(self.sysid, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
                    self.conn.mav.command_long_send(self.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER, 0, 0, 0, 0, 0)


@SITL_WORKER
def test_ardupilot_sitl_command_runs_instances_and_leaves_nothing_behind(tmp_path):
    """As px4-sitl: instance i sends to UDP 14540+i with system id i+1, it stays in the foreground, SIGTERM
    stops every instance; and nothing of ArduPilot listens on TCP."""
    work = tmp_path / "work"
    p = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "ardupilot-sitl", "--vehicles", "2", "--package",
                          PACKAGE, "--workdir", str(work), "--speedup", "2"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        conn = mavutil.mavlink_connection("udpin:127.0.0.1:14541")
        lines = [p.stdout.readline() for _ in range(3)]
        assert "udpin://0.0.0.0:14541" in lines[1] and "running" in lines[2], lines
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        conn.close()
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.get_srcSystem() == 2
        assert not _tcp_listeners(work), "ArduPilot listens on TCP"
    finally:
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "shut down" in out
    left = [c for c in Path("/proc").glob("[0-9]*/cmdline") if str(work) in _read(c)]
    assert not left, left


def _tcp_listeners(work: Path) -> list[str]:
    """The TCP sockets in LISTEN state held by processes started in ``work`` (from /proc, as ss reads it)."""
    inodes = set()
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        if str(work) in _read(cmd):
            try:
                inodes |= {os.readlink(fd)[8:-1] for fd in (cmd.parent / "fd").iterdir()
                           if os.readlink(fd).startswith("socket:[")}
            except OSError:
                continue
    rows = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:         # 0A: LISTEN
                rows.append(f[1])
    return rows


@SITL_WORKER
async def test_fly_ardupilot_vehicles_in_guided_a_pilot_taking_one_a_link_lost_on_another(tmp_path):
    """Three ArduCopter vehicles at 2x, flown with --set-params: FS_GCS_ENABLE (0) and BATT_FS_LOW_ACT (0)
    written and read back; fence uploaded, read back and enabled; armed and taken off in GUIDED; velocity
    setpoints. During coverage vehicle 2's pilot switches to LOITER: handed over, never commanded again, still
    up; vehicle 3's link fades out for 5 s: lost, then back and left to its autopilot, which lands it. MAVSDK
    refuses ArduPilot with the reason."""
    m = small_mission(40.0)
    bridge3 = API + 10
    with ArduCopterFleet(PACKAGE, start_homes(m), tmp_path / "ap", speedup=2.0, api_port=API, gcs_port=GCS):
        sdk = MavsdkLink("udpin://127.0.0.1:15540")
        with pytest.raises(LinkError, match="runs ArduCopter.*--backend pymavlink"):
            await sdk.connect(10)
        await sdk.close()
        with ArduPilot(GCS + 1, 2, lambda h: False) as pilot, LinkRelay(API + 2, bridge3) as relay:
            out = tmp_path / "run"
            task = asyncio.create_task(fly(FlyRequest(m, [*urls(2), f"udpin://127.0.0.1:{bridge3}"], out,
                                                      "pymavlink", set_params=True)))
            while not task.done():          # vehicle 2 taken, vehicle 3's link lost, once coverage is flown
                await asyncio.sleep(0.2)
                if any(e["event"] == "coverage_start" for e in events(out)) and pilot.took is None:
                    await asyncio.sleep(3.0)
                    pilot.take_when = lambda h: True
                    relay.drop(5.0)
            s = await task
            await asyncio.sleep(2.0)
            assert pilot.took is not None and pilot.modes[-1] == LOITER, pilot.modes
            assert pilot.height > 5.0           # still up, in the pilot's hands
        ev = events(out)
        fence = next(e for e in ev if e["event"] == "fence")
        assert all(r["ok"] and "identical" in r["detail"] for r in fence["report"]), fence
        link = MavlinkLink("udpin://127.0.0.1:15540")
        await link.connect(10)
        try:
            assert await link.get_param("FENCE_ENABLE", True) == 1
            assert await link.get_param("FS_GCS_ENABLE", True) == 5
        finally:
            await link.close()
    # GUIDED's limits read off the real autopilot (WPNAV_ACCEL 250 cm/s2 at PSC_JERK_XY 5): the filter brakes so
    braking = next(e for e in ev if e["event"] == "braking")
    assert braking["value"] == {"decel": 2.0, "delay_s": 0.5}, braking
    written = {(e["vehicle"], e["name"]): (e["was"], e["value"]) for e in ev if e["event"] == "param_set"}
    assert written[(1, "FS_GCS_ENABLE")] == (0, 5) and written[(3, "BATT_FS_LOW_ACT")] == (0, 2), written
    ph = {k: phases(out, k) for k in (1, 2, 3)}
    assert ph[2][-1] == "pilot" and ph[1][-1] == "landed", ph
    assert "lost" in ph[3] and ph[3][-1] in ("failsafe", "landed"), ph
    taken = next(e for e in ev if e["event"] == "pilot_takeover")
    assert taken["vehicle"] == 2 and taken["mode"] == "LOITER"
    # back, and never the bridge's again: ArduCopter's GCS failsafe (FS_GCS_ENABLE 5, Land) or the bridge's blind
    # Land while it was lost brings it down (README: which one did is not settled)
    back = next(e for e in ev if e["event"] == "vehicle_back" and e["vehicle"] == 3)
    assert back["mode"] in ("GUIDED", "LAND") and relay.dropped > 0, back
    ending = next(e for e in ev if e["event"] == "ending")
    assert ending["vehicles"] == [1], ending           # the bridge lands its own only
    assert s["J_final_fraction"] < 0.6      # one vehicle left after 3 s, braking as ArduCopter can (0.51 measured)
    assert s["min_separation"] > m.controller.d_ca


@SITL_WORKER
async def test_ardupilot_gcs_failsafe_when_the_bridge_is_no_longer_heard(tmp_path):
    """One ArduCopter vehicle at 2x, flown with --set-params (FS_GCS_ENABLE 5, Land). During coverage the
    bridge's transmissions stop reaching it (its telemetry still arrives): FS_GCS_TIMEOUT later ArduCopter says
    "GCS Failsafe" and lands on its own. The bridge, still hearing it, reports an autopilot failsafe named
    "gcs" and never commands it again."""
    m = load_mission(preset="ifac2022", overrides={**SMALL, "fleet": {"start": [[8.0, 2.0]]},
                                                    "run": {"duration": 40.0}})
    bridge = API + 10
    out = tmp_path / "run"
    with ArduCopterFleet(PACKAGE, start_homes(m), tmp_path / "ap", speedup=2.0, api_port=API, gcs_port=GCS), \
            LinkRelay(API, bridge) as relay:
        task = asyncio.create_task(fly(FlyRequest(m, [f"udpin://127.0.0.1:{bridge}"], out, "pymavlink",
                                                  set_params=True)))
        while not task.done():
            await asyncio.sleep(0.2)
            if relay.dropped == 0 and any(e["event"] == "coverage_start" for e in events(out)):
                await asyncio.sleep(2.0)
                relay.drop(30.0, up=False)          # 60 s of its time: it will not hear the bridge again
        s = await task
    ev = events(out)
    fs = [e for e in ev if e["event"] == "autopilot_failsafe"]
    assert len(fs) == 1 and fs[0]["vehicle"] == 1 and fs[0]["mode"] == "LAND", fs
    assert fs[0]["cause"] == "gcs" and any("GCS Failsafe" in t for t in fs[0]["autopilot_says"]), fs
    ph = phases(out, 1)
    assert ph[ph.index("in_coverage"):] == ["in_coverage", "failsafe"], ph     # never lost, left to its autopilot
    assert s["vehicles"]["1"]["phase"] == "failsafe"


def _flown(tlog: Path) -> tuple[list[int], list[int]]:
    """The autopilot's modes in turn (HEARTBEAT custom_mode) and the mission items it reported reached."""
    conn = mavutil.mavlink_connection(str(tlog))
    modes: list[int] = []
    reached: list[int] = []
    while (m := conn.recv_match(type=["HEARTBEAT", "MISSION_ITEM_REACHED"])) is not None:
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.type != M.MAV_TYPE_GCS and (not modes or modes[-1] != m.custom_mode):
            modes.append(m.custom_mode)
    conn.close()
    return modes, reached


@SITL_WORKER
async def test_lanes_flown_as_ardupilot_auto_missions(tmp_path):
    """plan.execution = "mission" on three ArduCopter vehicles at 2x: each one's survey lanes uploaded (its home
    as item 0) before it arms, flown in AUTO to the last waypoint, then GUIDED for the rest, and landed; the
    bridge covering from the positions reported meanwhile. ArduCopter loitering in AUTO at its mission's end
    is not taken for a takeover or a failsafe. Each has a camera (CAM1_TYPE 1): started with
    MAV_CMD_IMAGE_START_CAPTURE, its CAMERA_FEEDBACK photos recorded on the flown track, no virtual ones."""
    m = load_mission(preset="ifac2022", overrides={**SMALL, "plan": {"planner": "survey", "execution": "mission"}})
    out = tmp_path / "run"
    with ArduCopterFleet(PACKAGE, start_homes(m), tmp_path / "ap", speedup=2.0, api_port=API, gcs_port=GCS,
                         camera=True):
        s = await fly(FlyRequest(m, urls(3), out, "pymavlink", settings=FlightConfig(end_fraction=0.0,
                                                                                     time_limit=50.0),
                                 accept_risk=True))
    ev = events(out)
    kinds = [e["event"] for e in ev]
    up = next(e for e in ev if e["event"] == "mission_upload")
    assert len(up["report"]) == 3 and all(r["ok"] for r in up["report"]), up
    assert kinds.index("mission_upload") < kinds.index("arming") < kinds.index("mission_start") \
        < kinds.index("lanes_flown"), kinds
    assert not [e for e in ev if e["event"] in ("pilot_takeover", "autopilot_failsafe", "vehicle_out",
                                                 "separation_offboard")]
    n_items = int(up["report"][0]["detail"].split()[0])
    for k in (1, 2, 3):
        modes, reached = _flown(out / "tlogs" / f"vehicle_{k}.tlog")
        assert modes[modes.index(AUTO) + 1] == GUIDED, modes        # the lanes in AUTO, then the bridge's
        assert max(reached) == n_items - 1, (k, reached)             # every waypoint, to the last one
        assert phases(out, k)[-1] == "landed"
    _, a = read_ts(out)
    P = np.stack([a[:, [3 + 4 * i, 4 + 4 * i]] for i in range(3)], 1)
    assert min(min_separation(p) for p in P) >= m.controller.d_ca
    assert s["J_final_fraction"] < 0.5          # 0.08 measured at 60 s
    assert kinds.count("camera_start") == 3 and s["photos_virtual"] == 0, kinds
    rows = list(csv.DictReader((out / "images.csv").read_text().splitlines()))
    assert s["photos_captured"] == len(rows) >= 3 * 40          # one a second (of its time) over 50 s
    for k in (1, 2, 3):
        mine = [r for r in rows if int(r["vehicle"]) == k]
        assert [int(r["index"]) for r in mine] == list(range(1, len(mine) + 1))
        assert mine[0]["file"] == f"vehicle{k}_camera_00001.jpg"
        assert all(abs(float(r["pitch_deg"]) + 90.0) < 20.0 for r in mine)     # nadir, as the vehicle leans
        for r in mine[::7]:      # on the track, near its time (a loaded machine's ticks see positions late)
            near = np.abs(a[:, 0] - float(r["t"])) <= 0.5
            gap = np.hypot(*(P[near, k - 1] - [float(r["x"]), float(r["y"])]).T)
            assert gap.min() < 0.3, (k, r, gap.min())
    # the tlogs hold them too: the replay finds every photo of the coverage (and those before it)
    again = replay(sorted((out / "tlogs").glob("*.tlog")), tmp_path / "replay", m)
    assert again["photos_captured"] >= len(rows), again


@SITL_WORKER
@pytest.mark.skipif(not PX4_PACKAGE or not Path(PX4_PACKAGE).exists(), reason="no PX4 SITL package")
async def test_a_mixed_fleet_px4_and_ardupilot(tmp_path):
    """Vehicles 1 and 2 are PX4 SIH, vehicle 3 ArduCopter, in one mission at real time: each taken off, flown
    and landed by its own rules."""
    m = small_mission(25.0)
    homes = start_homes(m)
    with Px4Fleet(PX4_PACKAGE, homes[:2], tmp_path / "px4"), \
            ArduCopterFleet(PACKAGE, homes[2:], tmp_path / "ap", speedup=1.0, first=2) as ap:
        assert ap.n == 1
        out = tmp_path / "run"
        s = await fly(FlyRequest(m, ["udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542"],
                                 out, "pymavlink", accept_risk=True))
    ev = events(out)
    ph = {k: phases(out, k) for k in (1, 2, 3)}
    assert all(ph[k][-1] == "landed" for k in (1, 2, 3)), ph
    assert s["outcome"] == "completed" and s["J_final_fraction"] < 0.6      # 25 s of coverage
    checks = {r["check"] for e in ev if e["event"] == "preflight" for r in e["report"]}
    assert {"vehicle 1 COM_OBL_RC_ACT", "vehicle 2 COM_OBL_RC_ACT", "vehicle 3 FS_GCS_ENABLE"} <= checks, \
        sorted(checks)
    assert "vehicle 3 COM_OBL_RC_ACT" not in checks
    assert np.isfinite(s["min_separation"]) and s["min_separation"] > m.controller.d_ca
