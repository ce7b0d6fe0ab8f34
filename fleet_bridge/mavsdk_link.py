"""MAVSDK 4.x backend (in-process libmavsdk through ctypes): the primary way to fly PX4.

Positions are taken from GLOBAL_POSITION_INT through the MavlinkDirect plugin,
so they carry the vehicle's own time_boot_ms; commands go through the Action,
Offboard and Param plugins. One Mavsdk instance serves every vehicle on a URL.
"""
from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable
from pathlib import Path
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.camera import CameraAsync
from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceAsync, GeofenceData, Point, Polygon
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mavlink_direct import MavlinkMessage
from mavsdk.plugins.mission_raw import MissionItem as RawItem
from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw
from pymavlink.dialects.v20 import common as mav

from .autopilots import PX4
from .link import LinkError, MissionItem, Target, VehicleLink, clock
from .mavlink_link import CAMERA_ID

_SDKS: dict[str, Mavsdk] = {}
_USERS: dict[str, int] = {}      # links per URL: the last one to close destroys the Mavsdk instance
CAMERA_DISCOVERY_S = 3.0     # the camera heartbeats at 1 Hz; MAVSDK then asks for its information
TLOGGED = ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE",
           "HOME_POSITION", "GPS_RAW_INT", "BATTERY_STATUS", "ATTITUDE", "COMMAND_ACK", "CAMERA_IMAGE_CAPTURED")


def _packet(name: str, f: dict, sysid: int, encoder: mav.MAVLink) -> bytes | None:
    """Re-encode a MavlinkDirect field dict as the MAVLink packet the vehicle sent (for the tlog)."""
    cls = mav.mavlink_map.get(f.get("message_id"))
    if cls is None:
        return None
    try:
        msg = cls(*[f[n].encode() if isinstance(f[n], str) else f[n] for n in cls.fieldnames])   # char[] as bytes
        return msg.pack(encoder)
    except (KeyError, TypeError, ValueError, OverflowError):
        return None


class MavsdkLink(VehicleLink):
    backend = "mavsdk"

    def __init__(self, url: str, sysid: int | None = None, tlog: Path | None = None) -> None:
        super().__init__(url, sysid, tlog)
        self.system: Any = None
        self._tasks: list[asyncio.Task] = []
        self._sends: set[asyncio.Task] = set()     # setpoint calls under way
        self._encoder: Any = None
        self._camera_encoder: Any = None
        # MAVSDK plugins, made once the autopilot answered (connect)
        self.action: Any = None
        self.offboard: Any = None
        self.param: Any = None
        self.telemetry: Any = None
        self.direct: Any = None
        self.camera: Any = None
        self.geofence: Any = None
        self.mission: Any = None

    async def connect(self, timeout: float = 15.0) -> None:
        sdk = _SDKS.get(self.url)
        if sdk is None:
            sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            try:
                await sdk.add_any_connection(self.url)
            except Exception as e:
                raise LinkError(f"{self.url}: cannot open: {e}") from None
            _SDKS[self.url] = sdk
        _USERS[self.url] = _USERS.get(self.url, 0) + 1
        self._registered = True
        end = clock() + timeout
        while self.system is None:
            for s in await sdk.get_systems():
                if await s.has_autopilot() and (self.want_sysid is None or await s.get_system_id() == self.want_sysid):
                    self.system = s
                    break
            if self.system is None:
                if clock() > end:
                    raise LinkError(f"{self.url}: no autopilot" + (f" with system id {self.want_sysid}"
                                                                   if self.want_sysid else "") + " answered")
                await asyncio.sleep(0.2)
        self.state.sysid = await self.system.get_system_id()
        self._encoder = mav.MAVLink(None, srcSystem=self.state.sysid, srcComponent=1)
        self._camera_encoder = mav.MAVLink(None, srcSystem=self.state.sysid, srcComponent=CAMERA_ID)
        self.action = ActionAsync(self.system)
        self.offboard = OffboardAsync(self.system)
        self.param = ParamAsync(self.system)
        self.telemetry = TelemetryAsync(self.system)
        self.direct = MavlinkDirectAsync(self.system)
        self.camera = CameraAsync(self.system)
        self.geofence = GeofenceAsync(self.system)
        self.mission = MissionRawAsync(self.system)
        self._tasks = [asyncio.create_task(self._listen()), asyncio.create_task(self._stream())]
        await self.telemetry.set_rate_position(20.0)               # GLOBAL_POSITION_INT: the tick ...
        await self.telemetry.set_rate_position_velocity_ned(20.0)  # ... LOCAL_POSITION_NED: the height
        await self.wait_for(lambda: self.state.heartbeat_wall > 0, timeout, "a heartbeat")
        if self.state.family is not PX4:
            raise LinkError(f"{self.url}: vehicle {self.state.sysid} runs {self.state.family.name}; MAVSDK's "
                            "support for it is partial (its offboard and take-off are PX4's): fly it with "
                            "--backend pymavlink")
        try:    # a vehicle without GPS has no position: the preflight gate reports it
            await self.wait_for(lambda: self.state.t is not None and self.state.home is not None, 5.0, "position")
        except LinkError:
            pass

    async def _listen(self) -> None:
        sysid = self.state.sysid
        async for m in self.direct.subscribe_message(""):
            if m.system_id != sysid or not (m.component_id == 1 or (
                    m.component_id == CAMERA_ID and m.message_name == "CAMERA_IMAGE_CAPTURED")):
                continue
            f = json.loads(m.fields_json)
            self.state.apply(m.message_name, f, clock())
            if self.tlog and m.message_name in TLOGGED:
                pkt = _packet(m.message_name, f, sysid, self._encoder if m.component_id == 1 else self._camera_encoder)
                if pkt:
                    self.tlog.write_packet(pkt)

    def _send(self, target: Target) -> None:
        """Keep the setpoint MAVSDK re-sends equal to ours, so the time-to-live holds there too. The call is
        a task, kept until done; its failure is the stream's fault (counted, reported by the manager)."""
        task = asyncio.get_running_loop().create_task(self._push(target))
        self._sends.add(task)
        task.add_done_callback(self._sent)

    def _sent(self, task: asyncio.Task) -> None:
        self._sends.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self.stream_faults += 1
            self.stream_error = repr(task.exception())

    async def _push(self, target: Target) -> None:
        vel = VelocityNedYaw(*target.vel, 0.0)
        if target.pos is None:
            await self.offboard.set_velocity_ned(vel)
        else:
            await self.offboard.set_position_velocity_ned(PositionNedYaw(*target.pos, 0.0), vel)

    async def _call(self, what: str, coro: Awaitable[Any]) -> Any:
        try:
            return await coro
        except Exception as e:
            raise LinkError(f"{self}: {what} failed: {e}") from None

    async def arm(self) -> None:
        await self._call("arm", self.action.arm())

    async def disarm(self) -> None:
        await self._call("disarm", self.action.disarm())

    async def takeoff(self, alt_rel: float) -> None:
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(float(alt_rel)))
        await self._call("takeoff", self.action.takeoff())

    async def land(self) -> None:
        self.streaming = False
        await self._call("land", self.action.land())

    async def return_home(self) -> None:
        self.streaming = False
        await self._call("return", self.action.return_to_launch())

    async def hold(self) -> None:
        await self._call("hold", self.action.hold())
        self.streaming = False

    async def start_offboard(self) -> None:
        self.streaming = True
        await self._push(self.current_setpoint())
        await self._call("offboard start", self.offboard.start())

    async def start_capture(self, interval_s: float) -> None:
        """Through MAVSDK's Camera plugin, once it has discovered the vehicle's camera component."""
        try:
            async with asyncio.timeout(CAMERA_DISCOVERY_S):
                async for cams in self.camera.subscribe_camera_list():
                    if any(c.component_id == CAMERA_ID for c in cams.cameras):
                        break
        except TimeoutError:
            raise LinkError(f"{self}: no camera component answered") from None
        await self._call("start photo interval", self.camera.start_photo_interval(CAMERA_ID, interval_s))

    async def stop_capture(self) -> None:
        await self._call("stop photo interval", self.camera.stop_photo_interval(CAMERA_ID))

    async def trigger_distance(self, distance_m: float) -> None:
        """MAVSDK has no plugin call for it: a COMMAND_LONG through MavlinkDirect, waiting for its ack."""
        fields = {"target_system": self.state.sysid, "target_component": 1,
                  "command": mav.MAV_CMD_DO_SET_CAM_TRIGG_DIST, "confirmation": 0, "param1": distance_m,
                  "param2": 0, "param3": 1 if distance_m > 0 else 0, "param4": 0, "param5": 0, "param6": 0,
                  "param7": 0}
        msg = MavlinkMessage("COMMAND_LONG", 255, 190, self.state.sysid, 1, json.dumps(fields))
        ack = await self._call("camera trigger distance", self.direct.send_command(msg))
        result = json.loads(ack.fields_json or "{}").get("result") if ack is not None else None
        if result != mav.MAV_RESULT_ACCEPTED:
            raise LinkError(f"{self}: camera trigger distance refused (result {result})")

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        if not polygon:
            await self._call("clear geofence", self.geofence.clear_geofence())
            return
        fence = GeofenceData([Polygon([Point(lat, lon) for lat, lon in polygon], FenceType.INCLUSION)], [])
        await self._call("upload geofence", self.geofence.upload_geofence(fence))

    async def download_fence(self) -> list[tuple[float, float]]:
        fence = await self._call("download geofence", self.geofence.download_geofence())
        return [(p.latitude_deg, p.longitude_deg) for poly in fence.polygons
                if poly.fence_type == FenceType.INCLUSION for p in poly.points]

    async def upload_mission(self, items: list[MissionItem]) -> None:
        """Through MAVSDK's MissionRaw plugin: the items as MISSION_ITEM_INT, positions in 1e-7 degrees."""
        raw = [RawItem(seq, it.frame, it.command, int(seq == 0), 1, *it.params, round(it.lat * 1e7),
                       round(it.lon * 1e7), it.alt, mav.MAV_MISSION_TYPE_MISSION) for seq, it in enumerate(items)]
        await self._call("upload mission", self.mission.upload_mission(raw))

    async def start_mission(self) -> None:
        self.streaming = False
        await self._call("start mission", self.mission.start_mission())

    async def get_param(self, name: str, integer: bool) -> float:
        getter = self.param.get_param_int if integer else self.param.get_param_float
        return await self._call(f"read {name}", getter(name))

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        if integer:
            await self._call(f"set {name}", self.param.set_param_int(name, int(value)))
        else:
            await self._call(f"set {name}", self.param.set_param_float(name, float(value)))

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, *self._sends, return_exceptions=True)
        # every plugin goes before the Mavsdk instance it lives in, not whenever the garbage collector runs
        for plugin in (self.action, self.offboard, self.param, self.telemetry, self.direct, self.camera,
                       self.geofence, self.mission):
            if plugin is not None:
                plugin.destroy()
        self.action = self.offboard = self.param = self.telemetry = self.direct = self.camera = None
        self.geofence = self.mission = None
        if self.tlog:
            self.tlog.close()
        if getattr(self, "_registered", False):
            self._registered = False
            _USERS[self.url] -= 1
            if _USERS[self.url] == 0:   # destroyed explicitly: MAVSDK aborts when the GC does it later
                _USERS.pop(self.url)
                self.system = None
                _SDKS.pop(self.url).destroy()
