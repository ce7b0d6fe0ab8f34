"""A pilot on a PX4 SITL vehicle: a second MAVLink client on its GCS port that holds the sticks (MANUAL_CONTROL,
as QGroundControl's joystick does; PX4 SITL has no RC) and switches to Position when a condition on what the
vehicle reports first holds, as a pilot's mode switch would. It also sets parameters and injects failures."""
from __future__ import annotations

import asyncio
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink import mavutil

M = mavutil.mavlink
POSCTL = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3)      # PX4 main mode 3: Position
STICK_HZ = 20.0


@dataclass
class Seen:
    """What the vehicle reported last, on the GCS link."""

    mode: str = ""
    armed: bool = False
    height: float = math.nan              # LOCAL_POSITION_NED, up from where it booted
    modes: list[tuple[float, str]] = field(default_factory=list)   # (wall, mode) at each change
    texts: list[str] = field(default_factory=list)


class Pilot:
    def __init__(self, instance: int, take_when: Callable[[Seen], bool] | None = None, sticks: bool = True):
        self.sticks = sticks                   # a pilot's RC (else a ground station without a joystick)
        self.sysid = instance + 1
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}", source_system=240 + instance)
        self.take_when = take_when
        self.seen = Seen()
        self.took: float | None = None     # wall clock of the switch
        self.gps_lost: list[float] = []    # wall clock of a GPS loss it caused
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pilot-{self.sysid}", daemon=True)

    def __enter__(self) -> Pilot:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.conn.close()

    def _run(self) -> None:
        """A thread of its own, as an RC is: the bridge's event loop stalling must not stall the sticks
        (PX4 calls manual control lost after COM_RC_LOSS_T, 0.5 s)."""
        beat = 0.0
        while not self._stop.is_set():
            now = time.time()
            if now - beat >= 1.0:
                self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                beat = now
            if self.sticks:
                self.conn.mav.manual_control_send(self.sysid, 0, 0, 500, 0, 0)      # sticks centred: hold
            self._read()
            if self.take_when is not None and self.took is None and self.seen.armed and self.take_when(self.seen):
                self.took = time.time()
            if self.took is not None and self.seen.mode != "POSCTL" and now - self.took < 5.0:
                self.conn.mav.command_long_send(self.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, *POSCTL, 0, 0, 0, 0, 0)
            self._stop.wait(1.0 / STICK_HZ)

    def _read(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_srcSystem() != self.sysid:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.type != M.MAV_TYPE_GCS:
                mode = mavutil.mode_string_v10(m)
                if mode != self.seen.mode:
                    self.seen.modes.append((time.time(), mode))
                self.seen.mode, self.seen.armed = mode, bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "LOCAL_POSITION_NED":
                self.seen.height = -m.z
            elif kind == "STATUSTEXT":
                self.seen.texts.append(m.text)

    def modes_since(self, wall: float) -> list[str]:
        return [md for t, md in self.seen.modes if t >= wall]

    async def param(self, name: str, value: float, integer: bool = True) -> None:
        """Set a parameter and wait for PX4 to echo it."""
        kind = M.MAV_PARAM_TYPE_INT32 if integer else M.MAV_PARAM_TYPE_REAL32
        raw = struct.unpack("f", struct.pack("i", int(value)))[0] if integer else value   # PX4: int32 bytewise
        for _ in range(20):
            self.conn.mav.param_set_send(self.sysid, 1, name.encode(), raw, kind)
            await asyncio.sleep(0.25)
            m = self.conn.messages.get("PARAM_VALUE")
            if m is not None and m.param_id == name:
                return
        raise TimeoutError(f"PX4 did not echo {name}")

    def inject_gps_off(self) -> None:
        """PX4's failure injection (needs SYS_FAILURE_EN 1): every GPS receiver stops."""
        self.conn.mav.command_long_send(self.sysid, 1, M.MAV_CMD_INJECT_FAILURE, 0, M.FAILURE_UNIT_SENSOR_GPS,
                                        M.FAILURE_TYPE_OFF, 0, 0, 0, 0, 0)
