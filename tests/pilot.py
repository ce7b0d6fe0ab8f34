"""A pilot on a PX4 SITL vehicle: a second MAVLink client on its GCS port that holds the sticks (MANUAL_CONTROL,
as QGroundControl's joystick does; PX4 SITL has no RC) and switches to Position when a condition on what the
vehicle reports first holds, as a pilot's mode switch would. It also sets parameters.

The pilot runs in a process of its own, as an RC transmitter is its own device: PX4 calls manual control lost
after COM_RC_LOSS_T (0.5 s) without sticks, and a thread of the loaded test process once stalled that long
(PX4 then put the piloted vehicle in Hold). The test reads what the pilot saw through a pipe."""
from __future__ import annotations

import asyncio
import math
import multiprocessing as mp
import struct
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection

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


@dataclass(frozen=True)
class InMode:
    """When the pilot takes over: armed, in `mode` for at least `for_s`, and the height within (above, below)."""

    mode: str
    above: float = -math.inf
    below: float = math.inf
    for_s: float = 0.0

    def holds(self, seen: Seen) -> bool:
        if not (seen.armed and seen.mode == self.mode and self.above < seen.height < self.below):
            return False
        entered = next(t for t, md in reversed(seen.modes) if md == self.mode)
        return time.time() - entered >= self.for_s


def _heard(m, seen: Seen, params: dict, pipe: Connection) -> None:
    kind = m.get_type()
    if kind == "HEARTBEAT" and m.type != M.MAV_TYPE_GCS:
        mode, armed = mavutil.mode_string_v10(m), bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if mode != seen.mode:
            seen.modes.append((time.time(), mode))
            pipe.send(("mode", *seen.modes[-1]))
        if armed != seen.armed:
            pipe.send(("armed", armed))
        seen.mode, seen.armed = mode, armed
    elif kind == "LOCAL_POSITION_NED":
        seen.height = -m.z
        pipe.send(("height", seen.height))
    elif kind == "STATUSTEXT":
        pipe.send(("text", m.text))
    elif kind == "PARAM_VALUE" and params.pop(m.param_id, None) is not None:
        pipe.send(("param", m.param_id))


def _fly(instance: int, take: InMode | None, sticks: bool, pipe: Connection) -> None:
    """The pilot's process: sticks and heartbeat at their rates, what the vehicle says sent up the pipe,
    parameter sets taken from it."""
    sysid = instance + 1
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}", source_system=240 + instance)
    seen, took, beat = Seen(), None, 0.0
    params: dict[str, tuple[float, int]] = {}
    while True:
        if pipe.poll(0):
            cmd = pipe.recv()
            if cmd == "stop":
                break
            params[cmd[0]] = (cmd[1], cmd[2])
            beat = 0.0                                              # sent now, then each second until echoed
        now = time.time()
        if now - beat >= 1.0:
            conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            for name, (raw, kind) in params.items():
                conn.mav.param_set_send(sysid, 1, name.encode(), raw, kind)
            beat = now
        if sticks:
            conn.mav.manual_control_send(sysid, 0, 0, 500, 0, 0)      # sticks centred: hold
        while (m := conn.recv_match(blocking=False)) is not None:
            if m.get_srcSystem() == sysid:
                _heard(m, seen, params, pipe)
        if take is not None and took is None and take.holds(seen):
            took = time.time()
            pipe.send(("took", took))
        if took is not None and seen.mode != "POSCTL" and now - took < 5.0:
            conn.mav.command_long_send(sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, *POSCTL, 0, 0, 0, 0, 0)
        time.sleep(1.0 / STICK_HZ)
    conn.close()


class Pilot:
    def __init__(self, instance: int, take_when: InMode | None = None, sticks: bool = True):
        self.sysid = instance + 1
        self.seen = Seen()
        self.took: float | None = None     # wall clock of the switch
        self.gps_lost: list[float] = []    # wall clock of a GPS loss it caused
        self._echoed: set[str] = set()
        self._pipe, child = mp.Pipe()
        self._proc = mp.get_context("spawn").Process(target=_fly, args=(instance, take_when, sticks, child),
                                                     name=f"pilot-{self.sysid}", daemon=True)
        self._reader = threading.Thread(target=self._read, name=f"pilot-{self.sysid}-seen", daemon=True)

    def __enter__(self) -> Pilot:
        self._proc.start()
        self._reader.start()
        return self

    def __exit__(self, *exc) -> None:
        self._pipe.send("stop")
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._reader.join(timeout=5.0)

    def _read(self) -> None:
        """What the pilot's process saw, into `seen` (a thread: the test's loop may be busy)."""
        while True:
            try:
                what, *v = self._pipe.recv()
            except (EOFError, OSError):
                return
            if what == "mode":
                self.seen.modes.append((v[0], v[1]))
                self.seen.mode = v[1]
            elif what == "armed":
                self.seen.armed = v[0]
            elif what == "height":
                self.seen.height = v[0]
            elif what == "text":
                self.seen.texts.append(v[0])
            elif what == "took":
                self.took = v[0]
            elif what == "param":
                self._echoed.add(v[0])

    def modes_since(self, wall: float) -> list[str]:
        return [md for t, md in self.seen.modes if t >= wall]

    async def param(self, name: str, value: float, integer: bool = True) -> None:
        """Set a parameter (sent again each second by the pilot's process) and wait for PX4 to echo it."""
        kind = M.MAV_PARAM_TYPE_INT32 if integer else M.MAV_PARAM_TYPE_REAL32
        raw = struct.unpack("f", struct.pack("i", int(value)))[0] if integer else value   # PX4: int32 bytewise
        self._pipe.send((name, raw, kind))
        for _ in range(50):
            await asyncio.sleep(0.1)
            if name in self._echoed:
                return
        raise TimeoutError(f"PX4 did not echo {name}")
