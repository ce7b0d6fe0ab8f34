"""The vehicle link interface: what the mission manager needs from an autopilot, whatever the backend.

Both backends (MAVSDK and raw pymavlink) feed the same VehicleState from the
same MAVLink messages (as field dicts), so positions always carry the
vehicle's own timestamp (GLOBAL_POSITION_INT.time_boot_ms) and everything
received is also written to a tlog.
"""
from __future__ import annotations

import asyncio
import math
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from mission.errors import FleetBridgeError

from .autopilots import Family, Role, family

SETPOINT_TTL = 0.5        # s wall: a setpoint not refreshed within this is replaced by a stop (zero velocity)
SETPOINT_STREAM_HZ = 20.0
TIME_JUMP_S = 2.0         # s: a position whose vehicle time jumps further than this (beyond the wall time
TIME_RATE_MAX = 10.0      # elapsed, times this many: emulators run faster than real time) is not believed
AIRBORNE = (mav.MAV_LANDED_STATE_TAKEOFF, mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_LANDING)
Z_RESET_STEP_M = 0.5      # m: a local z step this much beyond the reported climb between two messages ...
Z_RESET_WINDOW_S = 0.5    # s: ... at most this far apart is an estimator height reset, not motion


class LinkError(FleetBridgeError, RuntimeError):
    """A vehicle that cannot be reached or refused a command; the message names it."""


def clock() -> float:
    """The bridge's clock: the event loop's time (monotonic; virtual under a test's fake-time loop)."""
    try:
        return asyncio.get_running_loop().time()
    except RuntimeError:
        return time.monotonic()


@dataclass(frozen=True)
class MissionItem:
    """One item of a mission the autopilot flies itself (MISSION_ITEM_INT): a MAV_CMD, its frame, params 1-4
    and a position (degrees, metres in the frame's sense; 0 where the command has none)."""

    command: int
    frame: int
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0


FEEDBACK_NOT_PHOTO = (1, 2)   # CAMERA_FEEDBACK flags: video, bad exposure (ardupilotmega's CAMERA_FEEDBACK_FLAGS)


@dataclass(frozen=True)
class Capture:
    """A photo the vehicle's camera reported: PX4's MAVLink camera component (CAMERA_IMAGE_CAPTURED) or
    ArduPilot's own camera driver (CAMERA_FEEDBACK, no file name: the camera's card names its files)."""

    t_boot: float                     # s, vehicle time
    lat: float
    lon: float
    alt_amsl: float
    index: int                        # 0 for the camera's first photo
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    file: str
    camera_attitude: bool = True      # the angles are the camera's (else the vehicle's: ArduPilot's feedback)


@dataclass
class VehicleState:
    sysid: int
    t: float | None = None            # vehicle time of the last position, s (time_boot_ms)
    lat: float = math.nan
    lon: float = math.nan
    alt_amsl: float = math.nan
    alt_rel: float = math.nan         # GLOBAL_POSITION_INT relative_alt: PX4's global estimate less home (jumpy)
    local_ned: tuple[float, float, float] | None = None    # LOCAL_POSITION_NED x, y, z (the estimator's frame)
    home_local: tuple[float, float, float] | None = None   # HOME_POSITION x, y, z in that frame
    z_resets: float = 0.0             # m: the local z's reset steps since (taken out of the height)
    flew: bool = False                # airborne since it armed: home's altitude stays latched until it disarms
    landed_height: float | None = None    # the height as it disarmed after flying (then PX4 moves home)
    _local_t: float = 0.0             # vehicle time of the last LOCAL_POSITION_NED
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_wall: float = 0.0        # loop time it arrived
    heartbeat_wall: float = 0.0
    armed: bool = False
    mode: str = "UNKNOWN"
    landed_state: int = 0             # MAV_LANDED_STATE
    battery: float = math.nan         # 0..1
    battery_time_s: float = math.nan  # the autopilot's estimate of the flight time left (BATTERY_STATUS), if any
    gps_fix: int = 0
    gps_wall: float = 0.0             # loop time of the last 3-D fix
    sensors_healthy: int = 0
    sensors_present: int = 0
    autopilot: int = 0                # MAV_AUTOPILOT of the heartbeat
    home: tuple[float, float, float] | None = None
    positions: int = 0
    updated: asyncio.Event = field(default_factory=asyncio.Event)
    rejected_positions: int = 0       # positions whose vehicle time jumped (a spoofer, a reboot): not believed
    texts: deque = field(default_factory=lambda: deque(maxlen=20))   # (severity, STATUSTEXT, clock()) of the autopilot
    captures: deque[Capture] = field(default_factory=lambda: deque(maxlen=10_000))  # not yet taken
    mission_seq: int = -1             # MISSION_CURRENT seq: the item the autopilot's mission flies to
    mission_reached: int = -1         # the last item MISSION_ITEM_REACHED reported
    mission_complete: bool = False    # MISSION_CURRENT mission_state COMPLETE, where the autopilot reports it
    listeners: set[Callable[[], None]] = field(default_factory=set)   # called after every message (wake-ups)

    @property
    def height(self) -> float:
        """m above home, from the smoothest estimate the autopilot gives: LOCAL_POSITION_NED z against home's
        local z, less the estimator's height resets seen since (PX4 does not move home's local z with them).
        GLOBAL_POSITION_INT relative_alt is the fallback only: on PX4 it is the global altitude estimate less
        home's and jumps by up to 1.9 m between messages 50 ms apart while the local z moves 0.06 m."""
        if self.local_ned is not None and self.home_local is not None:
            return self.home_local[2] - (self.local_ned[2] - self.z_resets)
        return self.alt_rel

    @property
    def ground_amsl(self) -> float:
        """m above sea level of the ground it takes off from, in the frame PX4 flies altitudes above sea level
        in: GLOBAL_POSITION_INT's altitude is its local estimate moved to the origin (their sum held within 0.02
        m on SIH). HOME_POSITION's altitude is the fallback only: before PX4's first arming it comes from the
        GNSS, -1.09..+0.85 m off that frame in six SIH tlogs, and a take-off to it plus z_c ended 9.1 m up."""
        if math.isfinite(self.alt_amsl):
            return self.alt_amsl - (self.height if self.airborne or self.flew else 0.0)
        return self.home[2] if self.home is not None else math.nan

    @property
    def family(self) -> Family:
        """Its autopilot's family (PX4 until a heartbeat says otherwise)."""
        return family(self.autopilot)

    async def next_position(self, timeout: float) -> bool:
        """Wait for the next position report (at most ``timeout`` s); False when none came."""
        self.updated.clear()
        try:
            async with asyncio.timeout(timeout):
                await self.updated.wait()
        except TimeoutError:
            return False
        return True

    def in_role(self, *roles: Role) -> bool:
        """Its mode plays one of ``roles`` for its autopilot."""
        return self.family.is_(self.mode, *roles)

    @property
    def landed(self) -> bool:
        return self.landed_state == mav.MAV_LANDED_STATE_ON_GROUND

    @property
    def airborne(self) -> bool:
        """Said to be in the air (taking off, flying, landing); False on the ground or before it says."""
        return self.landed_state in AIRBORNE

    @property
    def gps_ok(self) -> bool:
        return self.gps_fix >= 3 and bool(self.sensors_healthy & mav.MAV_SYS_STATUS_SENSOR_GPS)

    def warnings(self, since: float = -math.inf) -> list[str]:
        """The autopilot's warnings or worse (STATUSTEXT severity <= WARNING) since clock() ``since``, oldest first."""
        return [t for sev, t, wall in self.texts if sev <= mav.MAV_SEVERITY_WARNING and wall >= since]

    def last_warning(self) -> str | None:
        """The autopilot's most recent warning or worse, if any."""
        said = self.warnings()
        return said[-1] if said else None

    @property
    def prearm_ok(self) -> bool:
        """The autopilot's own pre-arm checks pass (PX4 reports them as a SYS_STATUS sensor bit)."""
        if self.sensors_healthy & mav.MAV_SYS_STATUS_PREARM_CHECK:
            return True
        # PX4 sets only the health bit (never "present"); an autopilot that reports neither: arming will tell
        return self.autopilot != mav.MAV_AUTOPILOT_PX4 and not self.sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK

    def apply(self, name: str, f: dict, now: float) -> None:
        """Update from one MAVLink message given as a field dict."""
        self._apply(name, f, now)
        for wake in tuple(self.listeners):
            wake()

    def _apply(self, name: str, f: dict, now: float) -> None:
        if name == "GLOBAL_POSITION_INT":
            self._global(f, now)
        elif name == "LOCAL_POSITION_NED":
            self._local(f)
        elif name == "HEARTBEAT":
            self._heartbeat(f, now)
        elif name == "EXTENDED_SYS_STATE":
            self.landed_state = f["landed_state"]
            self.flew = self.flew or self.airborne
        elif name == "SYS_STATUS":
            self.sensors_healthy = f["onboard_control_sensors_health"]
            self.sensors_present = f["onboard_control_sensors_present"]
            if f["battery_remaining"] >= 0:
                self.battery = f["battery_remaining"] / 100.0
        elif name == "BATTERY_STATUS":
            left = f.get("time_remaining", 0)           # an extension field: 0 = no estimate
            self.battery_time_s = float(left) if left and left > 0 else math.nan
        elif name == "GPS_RAW_INT":
            self.gps_fix = f["fix_type"]
            if self.gps_fix >= 3:
                self.gps_wall = now
        elif name == "STATUSTEXT":
            self.texts.append((int(f["severity"]), mavlink_text(f["text"]).strip(), now))
        elif name == "HOME_POSITION":
            self._home(f)
        elif name in ("CAMERA_IMAGE_CAPTURED", "CAMERA_FEEDBACK"):
            self._photo(name, f)
        elif name in ("MISSION_CURRENT", "MISSION_ITEM_REACHED"):
            self._mission_progress(name, f)

    def _heartbeat(self, f: dict, now: float) -> None:
        if f.get("autopilot") == mav.MAV_AUTOPILOT_INVALID:     # a ground station's
            return
        self.heartbeat_wall = now
        self.autopilot = f["autopilot"]
        armed = bool(f["base_mode"] & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        if self.flew and not armed:
            self.landed_height = self.height
        elif armed and not self.armed:
            self.landed_height = None
        self.armed = armed
        self.flew = self.flew and armed
        self.mode = self.family.mode_name(f["custom_mode"])

    def _home(self, f: dict) -> None:
        home = (f["latitude"] * 1e-7, f["longitude"] * 1e-7, f["altitude"] / 1000.0)
        local = (f["x"], f["y"], f["z"])
        if self.home is not None and self.home_local is not None and (self.airborne or self.flew):
            # from take-off to disarming home's altitude stays that of the ground the vehicle took off from.
            # PX4 moves it for 120 s after take-off (HomePosition's altitude correction, COM_HOME_EN: on SIH by
            # up to 1.9 m every 2 s), and a height against it had the altitude loop chase the jumps. Landed, it
            # goes on (heights of -0.6..+0.8 m read before disarming, PX4 SIH); disarmed, PX4 sets home where
            # the vehicle landed
            home = (home[0], home[1], self.home[2])
            local = (local[0], local[1], self.home_local[2])
        self.home, self.home_local = home, local

    def _photo(self, name: str, f: dict) -> None:
        if name == "CAMERA_IMAGE_CAPTURED":
            if f.get("capture_result") == 1:
                self.captures.append(Capture(f["time_boot_ms"] / 1000.0, f["lat"] * 1e-7, f["lon"] * 1e-7,
                                             f["alt"] / 1000.0, int(f["image_index"]), *euler_deg(f["q"]),
                                             mavlink_text(f["file_url"])))
        elif f.get("flags") not in FEEDBACK_NOT_PHOTO and self.t is not None:
            # ArduPilot's CAMERA_FEEDBACK: no boot time in it, so the last position's (it is sent as the camera
            # fires); its img_idx counts from 1
            self.captures.append(Capture(self.t, f["lat"] * 1e-7, f["lng"] * 1e-7, float(f["alt_msl"]),
                                         int(f["img_idx"]) - 1, float(f["yaw"]) % 360.0, float(f["pitch"]),
                                         float(f["roll"]), "", camera_attitude=False))

    def _mission_progress(self, name: str, f: dict) -> None:
        if name == "MISSION_CURRENT":
            self.mission_seq = int(f["seq"])
            self.mission_complete = f.get("mission_state", 0) == mav.MISSION_STATE_COMPLETE
        else:
            self.mission_reached = int(f["seq"])


    def _global(self, f: dict, now: float) -> None:
        t = f["time_boot_ms"] / 1000.0
        if self.t is not None:
            ahead = TIME_JUMP_S + TIME_RATE_MAX * max(0.0, now - self.position_wall)
            if t - self.t > ahead or self.t - t > TIME_JUMP_S:
                self.rejected_positions += 1
                return
        self.t = t
        self.lat, self.lon = f["lat"] * 1e-7, f["lon"] * 1e-7
        self.alt_amsl, self.alt_rel = f["alt"] / 1000.0, f["relative_alt"] / 1000.0
        self.vel_ned = (f["vx"] / 100.0, f["vy"] / 100.0, f["vz"] / 100.0)
        self.position_wall = now
        self.positions += 1
        self.updated.set()

    def _local(self, f: dict) -> None:
        t = f["time_boot_ms"] / 1000.0
        if self.local_ned is not None and 0.0 < t - self._local_t <= Z_RESET_WINDOW_S:
            # a step that the reported climb rate cannot explain is the estimator resetting its height
            step = f["z"] - self.local_ned[2] - f["vz"] * (t - self._local_t)
            if abs(step) > Z_RESET_STEP_M:
                self.z_resets += step
        self.local_ned, self._local_t = (f["x"], f["y"], f["z"]), t


def mavlink_text(v: str | bytes | bytearray | list[int]) -> str:
    """A MAVLink char[] field (bytes from pymavlink, str from MAVSDK's JSON) up to its first NUL."""
    text = v.decode(errors="replace") if isinstance(v, bytes) else str(v)
    return text.split("\x00")[0]


def euler_deg(q: Sequence[float]) -> tuple[float, float, float]:
    """(yaw 0..360, pitch, roll) in degrees of a MAVLink (w, x, y, z) attitude quaternion (NED, ZYX order)."""
    w, x, y, z = (float(v) for v in q)
    yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))) % 360.0
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
    roll = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    return yaw, pitch, roll


class Tlog:
    """A pymavlink-format telemetry log: 8-byte big-endian microseconds, then the raw MAVLink packet."""

    def __init__(self, path: Path):
        self.f = open(path, "ab", buffering=0)

    def write_packet(self, buf: bytes, wall: float | None = None) -> None:
        us = int((time.time() if wall is None else wall) * 1e6)
        self.f.write(us.to_bytes(8, "big") + bytes(buf))

    def close(self) -> None:
        self.f.close()


@dataclass(frozen=True)
class Target:
    """One offboard setpoint: NED velocity (m/s) and, for a trajectory setpoint, the NED position in the
    vehicle's own local frame (m) that the velocity feeds forward to; ``pos`` None is velocity only."""

    vel: tuple[float, float, float]
    pos: tuple[float, float, float] | None = None


class VehicleLink(ABC):
    """Common part of the backends: state, setpoint time-to-live, key (link URL, system id)."""

    backend = "base"
    # its vehicle lives in this event loop's time (the in-memory fleet): work done in a thread meanwhile would
    # let it fly on, under a virtual clock for as long as the loop idles, and make a flight unrepeatable
    in_loop_time = False

    def __init__(self, url: str, sysid: int | None = None, tlog: Path | None = None):
        self.url = url
        self.want_sysid = sysid
        self.state = VehicleState(sysid or 0)
        self.tlog = Tlog(tlog) if tlog else None
        self._sp = Target((0.0, 0.0, 0.0))
        self._sp_wall = 0.0
        self.stream_faults = 0        # sends that raised (reported by the manager) ...
        self.stream_error = ""        # ... and the last one's error
        self.untrusted = 0            # messages claiming this vehicle from another sender, dropped
        self.streaming = False        # the setpoint stream runs (offboard); False stops it commanding nothing

    @property
    def key(self) -> tuple[str, int]:
        return (self.url, self.state.sysid)

    def __repr__(self) -> str:
        return f"vehicle {self.state.sysid} on {self.url}"

    def set_velocity(self, vn: float, ve: float, vd: float) -> None:
        """Latest velocity setpoint (NED, m/s); the stream sends it until its time-to-live runs out."""
        self.set_target(Target((float(vn), float(ve), float(vd))))

    def set_target(self, target: Target) -> None:
        """Latest setpoint, sent at once while streaming and then at SETPOINT_STREAM_HZ until its time-to-live
        runs out."""
        self._sp = target
        self._sp_wall = clock()
        if self.streaming:
            self._send_counted(target)

    def current_setpoint(self) -> Target:
        """What the stream sends now: a stale setpoint becomes a stop (zero velocity, at its position if it
        had one, so the autopilot keeps the altitude too)."""
        if clock() - self._sp_wall > SETPOINT_TTL:
            return Target((0.0, 0.0, 0.0), self._sp.pos)
        return self._sp

    def _send(self, target: Target) -> None:
        """Put one setpoint on the link (the backends' offboard message)."""
        raise LinkError(f"{self}: this link cannot stream setpoints")

    def _send_counted(self, target: Target | None = None) -> None:
        """One send (the current setpoint by default); a fault in it, or in working out what to send, is
        counted and kept in ``stream_error`` for the manager to report, and the stream goes on (a silent
        stream would hand the vehicle to its offboard-loss failsafe)."""
        try:
            self._send(self.current_setpoint() if target is None else target)
        except Exception as e:
            self.stream_faults += 1
            self.stream_error = repr(e)

    async def _stream(self) -> None:
        """The setpoint stream, while ``streaming``."""
        while True:
            if self.streaming:
                self._send_counted()
            await asyncio.sleep(1.0 / SETPOINT_STREAM_HZ)

    async def wait_for(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        """Until cond() holds (checked at every message from the vehicle), or LinkError after timeout."""
        if cond():
            return
        changed = asyncio.Event()
        self.state.listeners.add(changed.set)
        try:
            async with asyncio.timeout(timeout):
                while not cond():
                    changed.clear()
                    await changed.wait()
        except TimeoutError:
            raise LinkError(f"{self}: timed out waiting for {what}") from None
        finally:
            self.state.listeners.discard(changed.set)

    async def start_capture(self, interval_s: float) -> None:
        """Photos every interval_s from the vehicle's camera component (MAV_CMD_IMAGE_START_CAPTURE)."""
        raise LinkError(f"{self}: this link has no camera")

    async def stop_capture(self) -> None:
        raise LinkError(f"{self}: this link has no camera")

    async def trigger_distance(self, distance_m: float) -> None:
        """A photo every distance_m flown, triggered by the autopilot (MAV_CMD_DO_SET_CAM_TRIGG_DIST; 0 stops)."""
        raise LinkError(f"{self}: this link has no camera trigger")

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        """The autopilot's own geofence: one inclusion polygon (lat, lon degrees), replacing any fence on board
        (the mission protocol's fence items; an empty list clears it)."""
        raise LinkError(f"{self}: this link cannot upload a geofence")

    async def download_fence(self) -> list[tuple[float, float]]:
        """The inclusion polygon the autopilot holds (empty: none), read back from it."""
        raise LinkError(f"{self}: this link cannot download a geofence")

    async def upload_mission(self, items: list[MissionItem]) -> None:
        """A mission for the autopilot to fly itself, replacing the one on board; its first item current."""
        raise LinkError(f"{self}: this link cannot upload a mission (plan.execution = \"mission\" is flown "
                        "with the pymavlink backend)")

    async def start_mission(self) -> None:
        """Into the autopilot's mission mode: it flies the uploaded mission from its current item."""
        raise LinkError(f"{self}: this link cannot fly a mission")

    # what each backend provides
    @abstractmethod
    async def connect(self, timeout: float = 15.0) -> None: ...
    @abstractmethod
    async def arm(self) -> None: ...
    @abstractmethod
    async def disarm(self) -> None: ...
    @abstractmethod
    async def takeoff(self, alt_rel: float) -> None: ...
    @abstractmethod
    async def land(self) -> None: ...
    @abstractmethod
    async def return_home(self) -> None: ...
    @abstractmethod
    async def hold(self) -> None: ...
    @abstractmethod
    async def start_offboard(self) -> None: ...
    @abstractmethod
    async def get_param(self, name: str, integer: bool) -> float: ...
    @abstractmethod
    async def set_param(self, name: str, value: float, integer: bool) -> None: ...
    @abstractmethod
    async def close(self) -> None: ...
