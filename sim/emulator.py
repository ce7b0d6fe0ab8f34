"""MAVLink kinematic emulator: N PX4-like vehicles on UDP that unmodified clients (MAVSDK, pymavlink) fly.

Vehicle i has system id i+1, binds UDP ``listen_base + i`` (0: any free port)
and sends to ``target_host:base_port + i``, like PX4 SITL instance i; a client
such as MAVSDK with ``udpin://0.0.0.0:14540`` answers to the port it hears from.
Simulated time runs ``speed_factor`` times faster than wall time (and waits when
the emulator itself is held up), and every timestamp, rate, timeout and fault
time below is simulated time.
"""
from __future__ import annotations

import asyncio
import math
import random
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from mission.errors import InputError
from mission.frames import geodetic_to_enu, spaced_homes
from mission.vehicle.px4 import Mode

from .camera import COMPONENT_ID as CAMERA_ID
from .camera import EmulatedCamera
from .fence import FenceStore
from .params import ParamServer
from .telemetry import DEFAULT_RATES, Faults, Streams, geodetic, message
from .vehicle import Refused, Vehicle

PHYSICS_HZ = 50.0
MAX_CATCH_UP_S = 0.1    # s of simulated time the physics catches up at once after the emulator was held up
# MAVLink FTP opcodes and errors (the answers of _ftp)
FTP_TERMINATE, FTP_RESET, FTP_LIST, FTP_OPEN_RO, FTP_READ, FTP_OPEN_WO = 1, 2, 3, 4, 5, 11
FTP_ACK, FTP_NAK = 128, 129
FTP_INVALID_SESSION, FTP_UNKNOWN, FTP_FILE_NOT_FOUND = 4, 7, 10
FORCE_MAGIC = 21196
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255     # 1.15.0 official

CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


@dataclass
class LinkStats:
    """One emulated vehicle's link as it saw it (emulate --stats-json, the fleet benchmarks)."""

    rx_packets: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    unsigned_refused: int = 0          # messages refused for their signature (with a signing key)
    commands: dict = field(default_factory=dict)
    motion_latency: deque = field(default_factory=lambda: deque(maxlen=20000))    # s wall: setpoint in -> applied
    response_latency: deque = field(default_factory=lambda: deque(maxlen=20000))  # s wall: position out -> setpoint in


class EmulatedVehicle(asyncio.DatagramProtocol):
    """One vehicle's MAVLink endpoint around its kinematic model."""

    def __init__(self, fleet: EmulatedFleet, index: int, home: tuple[float, float, float]):
        self.fleet = fleet
        self.index = index
        self.sysid = fleet.sysids[index]
        self.home = home
        self.model = Vehicle(self.sysid, seed=fleet.seed)
        self.model.home_amsl = home[2]
        self.faults = Faults(loss_in=fleet.loss, loss_out=fleet.loss, latency=fleet.latency)
        self.stats = LinkStats()
        self.streams = Streams()
        self.tx = self.codec(1)
        self.rx = self._parser()
        self.transport: asyncio.DatagramTransport | None = None
        self.target = (fleet.target_host, fleet.base_port + index)
        self._rng = random.Random(fleet.seed * 1000 + index)
        self.camera = EmulatedCamera(self) if fleet.camera else None
        self.fence = FenceStore(self.tx, self.model, home)
        self.params = ParamServer(self.tx, self.model)
        self._pending_sp: float | None = None
        self._position_sent: float | None = None

    # -- transport ---------------------------------------------------------
    def codec(self, component: int) -> mav.MAVLink:
        """The encoder of one of the vehicle's components; with the fleet's key it signs everything."""
        tx = mav.MAVLink(self, srcSystem=self.sysid, srcComponent=component)
        self._sign(tx)
        return tx

    def _parser(self) -> mav.MAVLink:
        """The decoder; with the fleet's key it refuses (as BAD_DATA) whatever is not signed with it."""
        rx = mav.MAVLink(None)
        rx.robust_parsing = True
        self._sign(rx)
        return rx

    def _sign(self, codec: mav.MAVLink) -> None:
        """MAVLink 2 signing (timestamps in 10 us since 2015-01-01), as a PX4 or ArduPilot build with it does."""
        key = self.fleet.signing_key
        if key is not None:
            codec.signing.secret_key = key
            codec.signing.sign_outgoing = True
            codec.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    @property
    def port(self) -> int:
        assert self.transport is not None, "not bound yet"
        return self.transport.get_extra_info("sockname")[1]

    @property
    def silent(self) -> bool:
        return self.faults.silent(self.model.t)

    def write(self, buf: bytes) -> None:
        """pymavlink's file: every packed message goes out through here."""
        if self.transport is None or self.silent:
            return
        if self.faults.loss_out and self._rng.random() < self.faults.loss_out:
            self.stats.dropped_out += 1
            return
        self.stats.tx_messages += 1
        if self.faults.latency > 0:
            delay = self.faults.latency / self.fleet.speed_factor
            asyncio.get_running_loop().call_later(delay, self._sendto, bytes(buf))
        else:
            self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(buf, self.target)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.stats.rx_packets += 1
        if self.silent:
            return
        if self.faults.loss_in and self._rng.random() < self.faults.loss_in:
            self.stats.dropped_in += 1
            return
        if self.faults.latency > 0:
            asyncio.get_running_loop().call_later(self.faults.latency / self.fleet.speed_factor, self.receive, data)
        else:
            self.receive(data)

    def receive(self, data: bytes) -> None:
        """Parse and handle bytes; malformed input is counted, never raised."""
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            self.stats.rx_bad += 1
            self.rx = self._parser()
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.rx_bad += 1
                self.stats.unsigned_refused += "signature" in str(m.reason)
                continue
            self.stats.rx_messages += 1
            try:
                self._handle(m)
            except (ValueError, TypeError, OverflowError, struct.error):
                self.stats.rx_bad += 1

    # -- incoming ------------------------------------------------------------
    def _for_me(self, m: Any) -> bool:
        return getattr(m, "target_system", 0) in (0, self.sysid)

    def _handle(self, m: Any) -> None:
        kind = m.get_type()
        if kind == "PING" and m.target_system == 0:
            self.tx.ping_send(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())
        elif kind == "TIMESYNC" and m.tc1 == 0:
            self.tx.timesync_send(int(self.model.t * 1e9), m.ts1)
        elif kind in _HANDLERS and self._for_me(m):
            _HANDLERS[kind](self, m)

    def _command_long(self, m: Any) -> None:
        self._route_command(m, False)

    def _command_int(self, m: Any) -> None:
        self._route_command(m, True)

    def _ftp(self, m: Any) -> None:
        """MAVLink FTP as this PX4 build answers a ground station: no file system behind it, so every open is
        NAK FileNotFound (MAVProxy then reads the parameters with PARAM_REQUEST_LIST) and a session that
        was never opened is NAK InvalidSession; other requests are NAK UnknownCommand."""
        if m.target_component not in (0, 1):
            return
        p = bytes(m.payload)
        seq, session, opcode = struct.unpack_from("<HBB", p)
        error = {FTP_OPEN_RO: FTP_FILE_NOT_FOUND, FTP_OPEN_WO: FTP_FILE_NOT_FOUND, FTP_LIST: FTP_FILE_NOT_FOUND,
                 FTP_TERMINATE: FTP_INVALID_SESSION, FTP_READ: FTP_INVALID_SESSION}.get(opcode, FTP_UNKNOWN)
        if opcode == FTP_RESET:
            reply = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_ACK, 0, opcode, 0, 0, 0)
        else:
            reply = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0) + bytes([error])
        self.tx.file_transfer_protocol_send(0, m.get_srcSystem(), m.get_srcComponent(), list(reply.ljust(251, b"\0")))

    def _takeoff(self, p: list[float]) -> None:
        """MAV_CMD_NAV_TAKEOFF as PX4 reads it: param7 AMSL (NaN: MIS_TAKEOFF_ALT above the vehicle), and a
        finite param5/param6 a latitude/longitude to fly to once at altitude."""
        alt = p[6] - self.home[2] if math.isfinite(p[6]) else None
        target = None
        if math.isfinite(p[4]) and math.isfinite(p[5]) and (p[4], p[5]) != (0.0, 0.0):
            e, n, _ = geodetic_to_enu(p[4], p[5], self.home[2], self.home)
            target = (float(n), float(e))
        self.model.takeoff(alt, target)

    def _route_command(self, m: Any, is_int: bool) -> None:
        """Commands to the camera component go to it (or nowhere, without one); the rest to the autopilot."""
        if getattr(m, "target_component", 0) != CAMERA_ID:
            self._command(m, is_int)
        elif self.camera is not None:
            self.camera.command(m, [m.param1, m.param2, m.param3, m.param4, m.x if is_int else m.param5,
                                    m.y if is_int else m.param6, m.z if is_int else m.param7])

    def _setpoint(self, m: Any) -> None:
        now = time.monotonic()
        if self._pending_sp is None:
            self._pending_sp = now
        if self._position_sent is not None:
            self.stats.response_latency.append(now - self._position_sent)
            self._position_sent = None
        try:
            self.model.offboard_setpoint(m.coordinate_frame, m.type_mask, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
        except Refused:
            pass

    def _command(self, m: Any, is_int: bool) -> None:
        cmd = m.command
        self.stats.commands[cmd] = self.stats.commands.get(cmd, 0) + 1
        p = [m.param1, m.param2, m.param3, m.param4, m.x if is_int else m.param5,
             m.y if is_int else m.param6, m.z if is_int else m.param7]
        result, follow = mav.MAV_RESULT_ACCEPTED, None
        v = self.model
        try:
            if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                force = math.isfinite(p[1]) and int(round(p[1])) == FORCE_MAGIC
                v.arm(force) if p[0] > 0.5 else v.disarm(force)
            elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
                self._takeoff(p)
            elif cmd == mav.MAV_CMD_NAV_LAND:
                v.land()
            elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                v.return_home()
            elif cmd == mav.MAV_CMD_DO_SET_MODE:
                mode = Mode.from_custom(int(p[1]), int(p[2]))
                if mode is None:
                    raise Refused(mav.MAV_RESULT_UNSUPPORTED, "mode not supported")
                v.request_mode(mode)
            elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.streams.set_interval(int(p[0]), p[1], v.t)
            elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
                follow = int(p[0])
                if not self._can_send(follow):
                    raise Refused(mav.MAV_RESULT_UNSUPPORTED, "message not supported")
            elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                follow = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            elif cmd == mav.MAV_CMD_DO_SET_CAM_TRIGG_DIST:
                if self.camera is None or not math.isfinite(p[0]) or p[0] < 0:
                    raise Refused(mav.MAV_RESULT_DENIED if self.camera else mav.MAV_RESULT_UNSUPPORTED, "no camera")
                self.camera.trigger_distance(p[0], math.isfinite(p[2]) and p[2] > 0.5)
            else:
                result = mav.MAV_RESULT_UNSUPPORTED
        except Refused as r:
            result = r.result
        self.tx.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if follow is not None and result == mav.MAV_RESULT_ACCEPTED:
            self._send(follow)

    # -- outgoing ------------------------------------------------------------
    def geodetic(self) -> tuple[float, float, float]:
        return geodetic(self.model, self.home)

    def _can_send(self, msg_id: int) -> bool:
        return msg_id in DEFAULT_RATES or msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION

    def _send(self, msg_id: int) -> None:
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.tx.autopilot_version_send(CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC,
                                           0x11, self.sysid)
            return
        msg = message(self.model, self.home, msg_id)
        if msg is None:
            return
        name, fields = msg
        if msg_id == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._position_sent = time.monotonic()
        getattr(self.tx, name.lower() + "_send")(**fields)

    def tick(self, dt: float) -> None:
        """Advance physics by dt and send what is due."""
        f, v = self.faults, self.model
        v.step(dt)
        for severity, text in v.said():
            self.tx.statustext_send(severity, text.encode()[:50])
        while v.mission.reached:
            self.tx.mission_item_reached_send(v.mission.reached.popleft())
        if self._pending_sp is not None:
            self.stats.motion_latency.append(time.monotonic() - self._pending_sp)
            self._pending_sp = None
        f.apply(v)
        for msg_id in self.streams.due(v.t):
            self._send(msg_id)
        self.fence.tick()
        if self.camera is not None:
            self.camera.tick()


_HANDLERS = {"COMMAND_LONG": EmulatedVehicle._command_long, "COMMAND_INT": EmulatedVehicle._command_int,
             "SET_POSITION_TARGET_LOCAL_NED": EmulatedVehicle._setpoint,
             "PARAM_REQUEST_LIST": lambda ev, m: ev.params.request_list(m),
             "PARAM_REQUEST_READ": lambda ev, m: ev.params.read(m), "PARAM_SET": lambda ev, m: ev.params.set(m),
             "FILE_TRANSFER_PROTOCOL": EmulatedVehicle._ftp,
             # the mission protocol: geofences (sim.fence); no mission or rally items
             "MISSION_COUNT": lambda ev, m: ev.fence.count(m), "MISSION_ITEM_INT": lambda ev, m: ev.fence.item(m),
             "MISSION_REQUEST_LIST": lambda ev, m: ev.fence.request_list(m),
             "MISSION_REQUEST_INT": lambda ev, m: ev.fence.request(m),
             "MISSION_REQUEST": lambda ev, m: ev.fence.request(m),
             "MISSION_CLEAR_ALL": lambda ev, m: ev.fence.clear(m)}


def _factory(ev: EmulatedVehicle) -> Callable[[], EmulatedVehicle]:
    """The protocol factory create_datagram_endpoint wants, for an endpoint made beforehand."""
    return lambda: ev


class EmulatedFleet:
    """N vehicles in one asyncio loop; ``async with EmulatedFleet(...)`` starts and stops them. ``seed``: the
    draw of the links' losses and of the vehicles' estimator errors (0: the same every time)."""

    def __init__(self, n: int, base_port: int = 14540, home: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
                 spacing: float = 2.5, speed_factor: float = 1.0, loss: float = 0.0, latency: float = 0.0,
                 listen_base: int = 0, target_host: str = "127.0.0.1", seed: int = 0,
                 homes: list[tuple[float, float, float]] | None = None, sysids: list[int] | None = None,
                 camera: bool = True, signing_key: bytes | None = None):
        if n < 1 or n > 250:
            raise InputError(f"--vehicles {n}: allowed 1..250")
        if not (math.isfinite(speed_factor) and speed_factor > 0):
            raise InputError(f"--speed-factor {speed_factor}: must be a finite number > 0")
        if not 0 <= loss < 1:
            raise InputError(f"--loss {loss}: allowed 0 <= P < 1")
        if not (math.isfinite(latency) and latency >= 0):
            raise InputError(f"--latency {latency}: must be a finite number >= 0")
        for flag, first in (("--base-port", base_port), ("--listen-base", listen_base or 1)):
            if not 1 <= first <= 65536 - n:        # every vehicle's port i = first + i a UDP port
                raise InputError(f"{flag} {first}: {n} vehicles need UDP ports {first}..{first + n - 1}, "
                                 f"within 1..65535")
        self.n, self.base_port, self.speed_factor = n, base_port, speed_factor
        self.loss, self.latency, self.seed = loss, latency, seed
        self.listen_base, self.target_host = listen_base, target_host
        self.homes = homes or spaced_homes(n, home, spacing)
        if len(self.homes) != n:
            raise InputError(f"{len(self.homes)} home points for {n} vehicles")
        self.sysids = sysids or list(range(1, n + 1))
        self.camera = camera              # each vehicle carries a camera component (id 100)
        self.signing_key = signing_key    # MAVLink 2 signing: only signed traffic in, everything out signed
        self.vehicles: list[EmulatedVehicle] = []
        self.t = 0.0
        self._task: asyncio.Task | None = None

    async def start(self) -> EmulatedFleet:
        loop = asyncio.get_running_loop()
        for i in range(self.n):
            ev = EmulatedVehicle(self, i, self.homes[i])
            port = self.listen_base + i if self.listen_base else 0
            try:
                await loop.create_datagram_endpoint(_factory(ev), local_addr=("127.0.0.1", port))
            except OSError as e:
                raise InputError(f"--listen-base {self.listen_base}: vehicle {i + 1} cannot listen on UDP {port} "
                                 f"({e.strerror}): another emulator or PX4 SITL holds it") from None
            self.vehicles.append(ev)
        self._task = asyncio.create_task(self._run())
        return self

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        for ev in self.vehicles:
            if ev.transport:
                ev.transport.close()

    async def __aenter__(self) -> EmulatedFleet:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _run(self) -> None:
        dt = 1.0 / PHYSICS_HZ
        loop = asyncio.get_running_loop()
        wall0 = loop.time()
        while True:
            target = (loop.time() - wall0) * self.speed_factor
            if target - self.t > MAX_CATCH_UP_S:
                # the emulator itself was held up (a loaded machine): its clock waits too, as an autopilot's does
                # not stop. Caught up in one go it would pass the setpoints queued meanwhile and judge their
                # stream lost (three vehicles in Return at once at 4x, after a 0.26 s stall of this process)
                wall0 += (target - self.t - MAX_CATCH_UP_S) / self.speed_factor
                target = self.t + MAX_CATCH_UP_S
            steps = 0
            while self.t + dt <= target + 1e-9 and steps < 50:
                self.t += dt
                for ev in self.vehicles:
                    ev.tick(dt)
                steps += 1
            await asyncio.sleep(max(0.0, (self.t + dt - target) / self.speed_factor))

    async def sleep(self, sim_seconds: float) -> None:
        """Wait for a span of simulated time."""
        end = self.t + sim_seconds
        while self.t < end:  # noqa: ASYNC110 - simulated time advances in physics steps of another task
            await asyncio.sleep(min(0.05, (end - self.t) / self.speed_factor + 0.001))

    def ports(self) -> list[int]:
        return [ev.port for ev in self.vehicles]

    def report(self) -> dict:
        """Link and setpoint statistics of every vehicle (for `emulate --stats-json` and benchmarks)."""
        vehicles: list[dict] = []
        out = {"sim_time": self.t, "vehicles": vehicles}
        for ev in self.vehicles:
            st = ev.model.stats
            vehicles.append({
                "sysid": ev.sysid, "setpoints": st.count, "setpoint_gaps_offboard": list(st.gaps),
                "motion_latency": list(ev.stats.motion_latency), "response_latency": list(ev.stats.response_latency),
                "rx_bad": ev.stats.rx_bad, "unsigned_refused": ev.stats.unsigned_refused,
                "tx_messages": ev.stats.tx_messages, "mode": ev.model.mode.name,
                "armed": ev.model.armed, "altitude": round(float(ev.model.altitude), 2)})
        return out
