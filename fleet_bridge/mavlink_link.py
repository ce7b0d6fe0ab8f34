"""Raw MAVLink backend (pymavlink codec on an asyncio UDP endpoint): commands and setpoints by hand."""
from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mav

from .autopilots import ARDUCOPTER, Role
from .link import LinkError, MissionItem, Target, VehicleLink, clock, mavlink_text
from .signing import refused, secure

CAMERA_ID = mav.MAV_COMP_ID_CAMERA     # the camera component of a vehicle (100)
CAMERA_MESSAGES = ("CAMERA_IMAGE_CAPTURED", "COMMAND_ACK")
VELOCITY_ONLY = 0xDC7   # ignore position, acceleration, yaw and yaw rate
TRAJECTORY = 0xDC0      # position with velocity feed-forward: ignore acceleration, yaw and yaw rate
# what the bridge asks every autopilot to stream (message id, interval in us): positions at the 20 Hz tick
# (LOCAL_POSITION_NED: the height, see VehicleState.height)
POSITION_RATES = ((mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000), (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000),
                  (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 200_000))
# ArduPilot streams little on a new link until asked (measured on its SITL: heartbeats only): what the preflight
# and the lifecycle read
ARDUPILOT_RATES = ((mav.MAVLINK_MSG_ID_SYS_STATUS, 500_000), (mav.MAVLINK_MSG_ID_GPS_RAW_INT, 500_000),
                   (mav.MAVLINK_MSG_ID_BATTERY_STATUS, 1_000_000))
RESULTS = {v: k for k, v in vars(mav).items() if k.startswith("MAV_RESULT_") and isinstance(v, int)}
MISSION_RESULTS = {v: k for k, v in vars(mav).items() if k.startswith("MAV_MISSION_") and isinstance(v, int)
                   and not k.startswith("MAV_MISSION_TYPE")}
MISSION_MESSAGES = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT")
FENCE, MISSION = mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_MISSION
TRANSFERS = {FENCE: "geofence", MISSION: "mission"}
VERTEX = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
TRANSFER_TIMEOUT_S = 1.0     # s for the autopilot's next mission-protocol message ...
TRANSFER_RETRIES = 5         # ... this many times, re-sending our last one, before the transfer fails


def type_mask(target: Target) -> tuple[int, tuple[float, float, float]]:
    """SET_POSITION_TARGET_LOCAL_NED's type mask and position fields for a setpoint."""
    return (VELOCITY_ONLY, (0.0, 0.0, 0.0)) if target.pos is None else (TRAJECTORY, target.pos)


def parse_udp(url: str) -> tuple[str, str, int]:
    u = urlparse(url)
    if u.scheme not in ("udpin", "udpout", "udp") or u.port is None:
        raise LinkError(f"{url}: the pymavlink backend takes udpin://HOST:PORT or udpout://HOST:PORT")
    return u.scheme, u.hostname or "0.0.0.0", u.port


class MavlinkLink(VehicleLink, asyncio.DatagramProtocol):
    backend = "pymavlink"

    def __init__(self, url: str, sysid: int | None = None, tlog: Path | None = None,
                 signing_key: bytes | None = None) -> None:
        """``signing_key``: MAVLink 2 signing, every message out signed and only messages signed with it in."""
        VehicleLink.__init__(self, url, sysid, tlog)
        self.scheme, self.host, self.port = parse_udp(url)
        self.remote = (self.host, self.port) if self.scheme == "udpout" else None
        self.tx = mav.MAVLink(self, srcSystem=255, srcComponent=190)
        self.rx = ardupilotmega.MAVLink(None)     # common's superset: ArduPilot's CAMERA_FEEDBACK parses too
        self.rx.robust_parsing = True
        if signing_key is not None:
            secure(self.tx, signing_key)
            secure(self.rx, signing_key)
        self.transport = None
        self._acks: dict[tuple[int, int], asyncio.Future] = {}     # (component, command)
        self._params: dict[str, asyncio.Future] = {}
        self._tasks: list[asyncio.Task] = []
        self.streaming = False
        self.peer: tuple | None = None      # the autopilot's address, pinned at its first heartbeat
        self._mission: asyncio.Queue | None = None     # mission-protocol messages while a transfer runs
        self._mission_type = FENCE                      # ... of this mission type

    # -- transport ---------------------------------------------------------
    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def write(self, buf: bytes) -> None:
        if self.transport is not None and self.remote is not None:
            self.transport.sendto(buf, self.remote)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            return
        now = clock()
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.untrusted += refused(m)      # unsigned or signed with another key: reported as untrusted
                continue
            src = m.get_srcSystem()
            autopilot_beat = m.get_type() == "HEARTBEAT" and m.autopilot != mav.MAV_AUTOPILOT_INVALID
            if self.want_sysid is None and autopilot_beat:
                self.want_sysid = src
            comp = m.get_srcComponent()
            if src != self.want_sysid or (comp != 1 and not (comp == CAMERA_ID and m.get_type() in CAMERA_MESSAGES)):
                continue
            if self.peer is None and autopilot_beat:
                self.peer = addr             # pinned: anything else claiming this vehicle is dropped
            if self.peer is None:
                continue                     # nothing is believed before the autopilot's heartbeat
            if addr != self.peer:
                self.untrusted += 1
                continue
            if self.remote is None or self.scheme != "udpout":
                self.remote = addr
            self.state.sysid = src
            if self.tlog:
                self.tlog.write_packet(m.get_msgbuf())
            self._take(m, comp, now)

    def _take(self, m: Any, comp: int, now: float) -> None:
        """A message believed to come from the vehicle: to the command, parameter or mission waiter, or the state."""
        name = m.get_type()
        if name == "COMMAND_ACK":
            fut = self._acks.get((comp, m.command))
            if fut and not fut.done():
                fut.set_result(m.result)
        elif name in MISSION_MESSAGES:
            if self._mission is not None and getattr(m, "mission_type", 0) == self._mission_type:
                self._mission.put_nowait(m)
        elif name == "PARAM_VALUE":
            fut = self._params.get(mavlink_text(m.param_id))
            if fut and not fut.done():
                fut.set_result((m.param_value, m.param_type))
        else:
            self.state.apply(name, m.to_dict(), now)

    # -- lifecycle -----------------------------------------------------------
    async def connect(self, timeout: float = 15.0) -> None:
        loop = asyncio.get_running_loop()
        local = (self.host, self.port) if self.scheme != "udpout" else ("0.0.0.0", 0)
        try:
            await loop.create_datagram_endpoint(lambda: self, local_addr=local)
        except OSError as e:
            raise LinkError(f"{self.url}: cannot open: {e}") from None
        self._tasks = [asyncio.create_task(self._heartbeats()), asyncio.create_task(self._stream())]
        await self.wait_for(lambda: self.state.heartbeat_wall > 0, timeout, "a heartbeat")
        rates = POSITION_RATES + (ARDUPILOT_RATES if self.state.family is ARDUCOPTER else ())
        for msg_id, interval_us in rates:
            await self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
        await self.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
        try:    # a vehicle without GPS has no position: the preflight gate reports it
            await self.wait_for(lambda: self.state.t is not None and self.state.home is not None, 3.0, "position")
        except LinkError:
            pass

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self.transport:
            self.transport.close()
            await asyncio.sleep(0)     # the socket closes on the loop's next turn: closed when close returns
        if self.tlog:
            self.tlog.close()

    async def _heartbeats(self) -> None:
        while True:
            self.tx.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            await asyncio.sleep(1.0)

    def _send(self, target: Target) -> None:
        mask, pos = type_mask(target)
        self.tx.set_position_target_local_ned_send(0, self.state.sysid, 1, mav.MAV_FRAME_LOCAL_NED, mask,
                                                   *pos, *target.vel, 0, 0, 0, 0, 0)

    # -- commands -------------------------------------------------------------
    async def command(self, cmd: int, *params: float, retries: int = 3, timeout: float = 0.5,
                      component: int = 1) -> None:
        p = list(params) + [self.state.family.unused_param] * (7 - len(params))
        loop = asyncio.get_running_loop()
        for _ in range(retries + 1):
            fut = loop.create_future()
            self._acks[(component, cmd)] = fut
            self.tx.command_long_send(self.state.sysid, component, cmd, 0, *p)
            try:
                result = await asyncio.wait_for(fut, timeout)
            except TimeoutError:
                continue
            if result == mav.MAV_RESULT_ACCEPTED:
                return
            raise LinkError(f"{self}: command {cmd} refused: {RESULTS.get(result, result)}")
        raise LinkError(f"{self}: command {cmd} not acknowledged")

    async def _mode(self, role: Role) -> None:
        main, sub = self.state.family.asks[role]
        await self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    async def arm(self) -> None:
        if self.state.family.takeoff_needs_mode:     # ArduCopter arms and takes off in GUIDED
            await self._mode(Role.OFFBOARD)
        await self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    async def disarm(self) -> None:
        await self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)

    async def takeoff(self, alt_rel: float) -> None:
        alt = alt_rel if self.state.family.takeoff_alt_relative else self.state.ground_amsl + alt_rel
        await self.command(mav.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, alt)

    async def land(self) -> None:
        self.streaming = False
        await self.command(mav.MAV_CMD_NAV_LAND)

    async def return_home(self) -> None:
        self.streaming = False
        await self.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    async def hold(self) -> None:
        await self._mode(Role.HOLD)
        self.streaming = False

    async def start_offboard(self) -> None:
        self.streaming = True
        self._send(self.current_setpoint())
        await asyncio.sleep(0.1)
        await self._mode(Role.OFFBOARD)

    async def start_capture(self, interval_s: float) -> None:
        await self.command(mav.MAV_CMD_IMAGE_START_CAPTURE, 0, interval_s, 0,
                           component=self.state.family.camera_component)

    async def stop_capture(self) -> None:
        await self.command(mav.MAV_CMD_IMAGE_STOP_CAPTURE, 0, component=self.state.family.camera_component)

    async def trigger_distance(self, distance_m: float) -> None:
        await self.command(mav.MAV_CMD_DO_SET_CAM_TRIGG_DIST, distance_m, 0, 1 if distance_m > 0 else 0)

    # -- the mission protocol: the fence (MAV_MISSION_TYPE_FENCE) and missions (MAV_MISSION_TYPE_MISSION) ------
    async def _exchange(self, send: Callable[[], None], want: tuple[str, ...], seq: int | None = None) -> Any:
        """Send (and re-send on silence) until the autopilot answers with one of ``want`` (item ``seq``)."""
        assert self._mission is not None
        for _ in range(TRANSFER_RETRIES + 1):
            send()
            try:
                async with asyncio.timeout(TRANSFER_TIMEOUT_S):
                    while True:
                        m = await self._mission.get()
                        if m.get_type() in want and (seq is None or m.seq == seq):
                            return m
            except TimeoutError:
                continue
        raise LinkError(f"{self}: {TRANSFERS[self._mission_type]} transfer: no answer (waiting for "
                        f"{' or '.join(want)})")

    async def _upload(self, items: list[MissionItem], mission_type: int) -> None:
        """The items as the autopilot asks for them, until it acknowledges the whole (re-sent on silence)."""
        sid, n, what = self.state.sysid, len(items), TRANSFERS[mission_type]

        def item(seq: int) -> None:
            it = items[seq]
            self.tx.mission_item_int_send(sid, 1, seq, it.frame, it.command, int(seq == 0), 1, *it.params,
                                          round(it.lat * 1e7), round(it.lon * 1e7), it.alt, mission_type)
        self._mission, self._mission_type = asyncio.Queue(), mission_type
        try:
            last: Callable[[], None] = partial(self.tx.mission_count_send, sid, 1, n, mission_type)
            while True:
                m = await self._exchange(last, ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
                if m.get_type() == "MISSION_ACK":
                    if m.type != mav.MAV_MISSION_ACCEPTED:
                        raise LinkError(f"{self}: {what} refused: {MISSION_RESULTS.get(m.type, m.type)}")
                    break
                if not 0 <= m.seq < n:
                    raise LinkError(f"{self}: {what} upload: the autopilot asked for item {m.seq} of {n}")
                last = partial(item, m.seq)
        finally:
            self._mission = None

    async def upload_mission(self, items: list[MissionItem]) -> None:
        await self._upload(items, MISSION)

    async def start_mission(self) -> None:
        self.streaming = False
        await self._mode(Role.MISSION)

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        n = len(polygon)
        await self._upload([MissionItem(VERTEX, mav.MAV_FRAME_GLOBAL, (n, 0, 0, 0), lat, lon) for lat, lon in polygon],
                           FENCE)
        if self.state.family is ARDUCOPTER:      # PX4 keeps an uploaded fence; ArduCopter's is off until enabled
            await self.set_param("FENCE_ENABLE", 1, True)
            if await self.get_param("FENCE_ENABLE", True) != 1:
                raise LinkError(f"{self}: geofence uploaded but FENCE_ENABLE did not take 1")

    async def download_fence(self) -> list[tuple[float, float]]:
        sid = self.state.sysid
        self._mission, self._mission_type = asyncio.Queue(), FENCE
        try:
            m = await self._exchange(partial(self.tx.mission_request_list_send, sid, 1, FENCE), ("MISSION_COUNT",))
            points = []
            for seq in range(m.count):
                it = await self._exchange(partial(self.tx.mission_request_int_send, sid, 1, seq, FENCE),
                                          ("MISSION_ITEM_INT",), seq)
                if it.command == VERTEX:
                    points.append((it.x * 1e-7, it.y * 1e-7))
            self.tx.mission_ack_send(sid, 1, mav.MAV_MISSION_ACCEPTED, FENCE)
            return points
        finally:
            self._mission = None

    async def get_param(self, name: str, integer: bool) -> float:
        loop = asyncio.get_running_loop()
        for _ in range(3):
            fut = loop.create_future()
            self._params[name] = fut
            self.tx.param_request_read_send(self.state.sysid, 1, name.encode(), -1)
            try:
                value, _ = await asyncio.wait_for(fut, 1.0)
            except TimeoutError:
                continue
            if integer and self.state.family.bytewise_params:
                return struct.unpack("<i", struct.pack("<f", value))[0]
            return round(value) if integer else value
        raise LinkError(f"{self}: parameter {name} not answered")

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        loop = asyncio.get_running_loop()
        bytewise = integer and self.state.family.bytewise_params
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if bytewise else float(value)
        ptype = mav.MAV_PARAM_TYPE_INT32 if integer else mav.MAV_PARAM_TYPE_REAL32
        for _ in range(3):
            fut = loop.create_future()
            self._params[name] = fut
            self.tx.param_set_send(self.state.sysid, 1, name.encode(), wire, ptype)
            try:
                await asyncio.wait_for(fut, 1.0)
                return
            except TimeoutError:
                continue
        raise LinkError(f"{self}: parameter {name} not set")
