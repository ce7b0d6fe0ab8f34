"""ArduCopter SITL with its built-in physics: N real ArduCopter instances on this machine (fleet_bridge.sitl).

A package is an ArduCopter SITL tree (``bin/arducopter`` and ``params/copter.parm``, the defaults ArduPilot's
own autotest flies its quad with) or a ``.tar.gz`` of one. Instance i has system id i+1 and sends MAVLink
to UDP 14540+i, the port PX4 SITL's offboard link uses, so ``fly --vehicle udpin://0.0.0.0:14540`` works
unchanged; its second MAVLink port sends to UDP 18570+i (PX4's GCS port number: a ground station or a
pilot listens there). ArduPilot's serial ports would otherwise listen on TCP on every address; its RC
input (UDP 5501+10i) still does, as ArduPilot's SITL always binds it.

At 1x ArduCopter's EKF takes about 41 s to use GPS (arming is refused until then). The instances boot at
BOOT_SPEEDUP, and once each one's EKF uses GPS (EKF_STATUS_REPORT, read on its second port) its
SIM_SPEEDUP is set to the speed asked for: ready in about 5 s, then flown at that speed.

With ``camera`` each instance boots with a camera (CAM1_TYPE 1, a servo-triggered one, which SITL
simulates): it takes MAV_CMD_IMAGE_START_CAPTURE and DO_SET_CAM_TRIGG_DIST and reports each photo as
CAMERA_FEEDBACK (measured). ArduPilot reads CAM1_TYPE at boot only, so it is set and the instance rebooted.
"""
from __future__ import annotations

import time
from pathlib import Path

from pymavlink import mavutil

from .px4_sitl import API_PORT, GCS_LISTEN
from .sitl import SitlError, SitlFleet

BOOT_SPEEDUP = 10.0
READY_TIMEOUT_S = 60.0     # wall s for an instance's EKF to use GPS at BOOT_SPEEDUP (about 4 s here)
EKF_POS_HORIZ_ABS, EKF_CONST_POS_MODE = 16, 128     # EKF_STATUS_REPORT flags


class ArduCopterFleet(SitlFleet):
    """N ArduCopter SITL instances; ``with ArduCopterFleet(package, homes, speedup=S) as fleet:``."""

    what = "ArduCopter SITL"
    missing = "no bin/arducopter with its params/copter.parm inside (an ArduCopter SITL build, or its .tar.gz)"

    def __init__(self, package: str | Path, homes: list[tuple[float, float, float]], workdir: str | Path | None = None,
                 speedup: float = 1.0, first: int = 0, api_port: int = API_PORT, gcs_port: int = GCS_LISTEN,
                 camera: bool = False):
        """``first``: the number of the first instance (system id first+1, ports +first): beside PX4 SITL
        instances 0..first-1 in one fleet. ``api_port``, ``gcs_port``: instance 0's (tests move them off PX4's)."""
        super().__init__(package, homes, workdir)
        if not 0.1 <= speedup <= 100:
            raise SitlError(f"--speedup {speedup:g}: allowed 0.1..100")
        self.speedup, self.first, self.api_port, self.gcs_port = speedup, first, api_port, gcs_port
        self.camera = camera
        self.boot_speedup = max(speedup, BOOT_SPEEDUP)

    def start(self) -> ArduCopterFleet:
        super().start()
        try:
            for i in range(self.n):
                self._ready(i)
        except BaseException:
            self.stop()
            raise
        return self

    def _ready(self, i: int) -> None:
        """Wait on instance i's second port until its EKF uses GPS (with ``camera``: set CAM1_TYPE, reboot, and
        wait again: ArduPilot takes the camera's type at boot, and a defaults file did not set it), then set
        its speed to the one asked for."""
        j = self.first + i
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port + j}", source_system=250,
                                          source_component=mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER)
        try:
            self._wait_ekf(conn, i)
            if self.camera:
                self._param(conn, i, "CAM1_TYPE", 1.0)
                conn.mav.command_long_send(j + 1, 1, mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0,
                                           0, 0, 0, 0)
                time.sleep(1.0)       # it stops reporting the EKF before the next boot says anything
                self._wait_ekf(conn, i)
            if self.boot_speedup != self.speedup:
                self._param(conn, i, "SIM_SPEEDUP", self.speedup)
        finally:
            conn.close()

    def _wait_ekf(self, conn: mavutil.mavfile, i: int) -> None:
        j = self.first + i
        end, asked = time.monotonic() + READY_TIMEOUT_S, 0.0
        while True:
            if time.monotonic() > end or self.dead():
                raise SitlError(f"ArduCopter instance {i}: its EKF did not use GPS within {READY_TIMEOUT_S:g} s"
                                + ("; it stopped, its log ends: " + self.log(i).strip()[-300:]
                                   if self.dead() else ""))
            if time.monotonic() - asked > 1.0:      # a ground station's heartbeat opens the channel
                conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                conn.mav.command_long_send(j + 1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mavutil.mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 200_000, 0, 0, 0, 0, 0)
                asked = time.monotonic()
            m = conn.recv_match(type="EKF_STATUS_REPORT", blocking=True, timeout=0.5)
            if m is not None and m.flags & EKF_POS_HORIZ_ABS and not m.flags & EKF_CONST_POS_MODE:
                return

    def _param(self, conn: mavutil.mavfile, i: int, name: str, value: float) -> None:
        for _ in range(10):
            conn.mav.param_set_send(self.first + i + 1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None and m.param_id == name and abs(m.param_value - value) < 1e-3:
                return
        raise SitlError(f"ArduCopter instance {i}: {name} {value:g} not taken")

    def find_tree(self, root: Path) -> Path | None:
        for cand in [root, *sorted(p.parent.parent for p in root.glob("*/bin/arducopter"))]:
            if (cand / "bin" / "arducopter").is_file() and (cand / "params" / "copter.parm").is_file():
                return cand
        return None

    def binary(self, tree: Path) -> Path:
        return tree / "bin" / "arducopter"

    def command(self, i: int, home: tuple[float, float, float], wd: Path) -> tuple[list[str], dict[str, str]]:
        assert self.tree is not None
        lat, lon, alt = home
        j = self.first + i
        return [str(self.binary(self.tree)), "--model", "quad", "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0",
                "--defaults", str(self.tree / "params" / "copter.parm"), "-I", str(j), "--sysid", str(j + 1), "-w",
                "--speedup", f"{self.boot_speedup:g}", "--serial0", f"udpclient:127.0.0.1:{self.api_port + j}",
                "--serial1", f"udpclient:127.0.0.1:{self.gcs_port + j}", "--serial2", "none"], {}
