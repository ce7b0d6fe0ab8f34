"""The emulated vehicle's camera: a MAVLink Camera Protocol v2 component (id 100) beside the autopilot.

What ground stations and MAVSDK's Camera plugin use: a 1 Hz HEARTBEAT of type
MAV_TYPE_CAMERA; CAMERA_INFORMATION, CAMERA_SETTINGS, STORAGE_INFORMATION,
CAMERA_CAPTURE_STATUS and a past CAMERA_IMAGE_CAPTURED on request
(MAV_CMD_REQUEST_MESSAGE, and the older MAV_CMD_REQUEST_CAMERA_* commands);
MAV_CMD_IMAGE_START_CAPTURE (a single photo, N photos, or every interval until
stopped) and MAV_CMD_IMAGE_STOP_CAPTURE; MAV_CMD_SET_CAMERA_MODE (image mode);
and, through the autopilot as PX4's camera trigger does,
MAV_CMD_DO_SET_CAM_TRIGG_DIST (a photo every N metres flown).
Every photo is announced with CAMERA_IMAGE_CAPTURED: the vehicle's position
and the camera's attitude at capture time, a zero-based image index, a file
name. No image is made: the poses are what the mission records.
"""
from __future__ import annotations

import math
import time
from typing import Any, ClassVar, Protocol

from pymavlink.dialects.v20 import common as mav

from .vehicle import Vehicle

COMPONENT_ID = mav.MAV_COMP_ID_CAMERA        # 100
STORAGE_MIB = 64_000.0
IMAGE_MIB = 8.0
HFOV_DEG, RESOLUTION = 73.7, (4000, 3000)     # a 4:3 mapping camera, nadir
SENSOR_MM = (13.2, 8.8)


def _text(s: str, n: int) -> list[int]:
    b = s.encode()[:n]
    return list(b) + [0] * (n - len(b))


def attitude_quaternion(yaw: float, pitch: float) -> list[float]:
    """(w, x, y, z) of the camera: yaw about down, then the gimbal pitch (NED, radians)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return [cy * cp, -sy * sp, cy * sp, sy * cp]


class CameraHost(Protocol):
    """What the camera needs of the vehicle it is mounted on (sim.emulator.EmulatedVehicle is one)."""

    sysid: int
    model: Vehicle

    def codec(self, component: int) -> mav.MAVLink: ...

    def geodetic(self) -> tuple[float, float, float]: ...


class EmulatedCamera:
    def __init__(self, vehicle: CameraHost, pitch_deg: float = -90.0):
        self.v = vehicle
        self.tx = vehicle.codec(COMPONENT_ID)
        self.pitch = math.radians(pitch_deg)
        self.interval = 0.0           # s between photos while capturing (0: not capturing)
        self.remaining = 0            # photos still to take (0 with an interval: until stopped)
        self.next_t = math.inf
        self.count = 0
        self.last_heartbeat = -math.inf
        self.captured: list[dict] = []     # what was announced, for re-requests and tests
        self.distance = 0.0           # m between photos when the autopilot triggers by distance (0: off)
        self._last_shot_at: tuple[float, float] | None = None

    def trigger_distance(self, distance: float, now: bool) -> None:
        """MAV_CMD_DO_SET_CAM_TRIGG_DIST on the autopilot: a photo every ``distance`` m flown (0 stops)."""
        self.distance = max(0.0, distance)
        self._last_shot_at = None
        if now and self.distance > 0:
            self._shoot()

    def _boot_ms(self) -> int:
        return int(self.v.model.t * 1000) & 0xFFFFFFFF

    # -- commands --------------------------------------------------------------
    def command(self, m: Any, p: list[float]) -> None:
        cmd = m.command
        result, follow = mav.MAV_RESULT_ACCEPTED, None
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            follow = (int(p[0]), int(p[1]) if math.isfinite(p[1]) else 0)
            if follow[0] not in self._answers:
                result = mav.MAV_RESULT_UNSUPPORTED
            elif follow[0] == mav.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED and not 0 <= follow[1] < len(self.captured):
                result = mav.MAV_RESULT_FAILED
        elif cmd in _LEGACY_REQUESTS:
            follow = (_LEGACY_REQUESTS[cmd], 0)
        elif cmd == mav.MAV_CMD_IMAGE_START_CAPTURE:
            interval = p[1] if math.isfinite(p[1]) else 0.0
            total = int(p[2]) if math.isfinite(p[2]) else 0
            if not math.isfinite(interval) or interval < 0 or total < 0 or (total != 1 and interval <= 0):
                result = mav.MAV_RESULT_DENIED
            else:
                self.interval, self.remaining = (interval if total != 1 else 0.0), total
                self.next_t = self.v.model.t
        elif cmd == mav.MAV_CMD_IMAGE_STOP_CAPTURE:
            self.interval, self.remaining, self.next_t = 0.0, 0, math.inf
        elif cmd == mav.MAV_CMD_SET_CAMERA_MODE:
            result = mav.MAV_RESULT_ACCEPTED if int(p[1]) == mav.CAMERA_MODE_IMAGE else mav.MAV_RESULT_UNSUPPORTED
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        self.tx.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if follow is not None and result == mav.MAV_RESULT_ACCEPTED:
            self._answers[follow[0]](self, follow[1])

    # -- messages -----------------------------------------------------------------
    def _information(self, _arg: int = 0) -> None:
        f = SENSOR_MM[0] / 2 / math.tan(math.radians(HFOV_DEG / 2))
        self.tx.camera_information_send(
            self._boot_ms(), _text("fleet-bridge", 32), _text("emulated mapping camera", 32), 0x01000000, f,
            SENSOR_MM[0], SENSOR_MM[1], RESOLUTION[0], RESOLUTION[1], 0,
            mav.CAMERA_CAP_FLAGS_CAPTURE_IMAGE, 0, b"")

    def _settings(self, _arg: int = 0) -> None:
        self.tx.camera_settings_send(self._boot_ms(), mav.CAMERA_MODE_IMAGE)

    def _storage(self, _arg: int = 0) -> None:
        used = self.count * IMAGE_MIB
        self.tx.storage_information_send(self._boot_ms(), 1, 1, mav.STORAGE_STATUS_READY, STORAGE_MIB, used,
                                         STORAGE_MIB - used, 90.0, 60.0)

    def _status(self, _arg: int = 0) -> None:
        busy = self.next_t < math.inf
        status = (3 if busy else 2) if self.interval > 0 else (1 if busy else 0)
        self.tx.camera_capture_status_send(self._boot_ms(), status, 0, self.interval, 0,
                                           STORAGE_MIB - self.count * IMAGE_MIB, self.count)

    def _resend(self, index: int) -> None:
        self._announce(self.captured[index])

    _answers: ClassVar[dict] = {mav.MAVLINK_MSG_ID_CAMERA_INFORMATION: _information,
                                mav.MAVLINK_MSG_ID_CAMERA_SETTINGS: _settings,
                                mav.MAVLINK_MSG_ID_STORAGE_INFORMATION: _storage,
                                mav.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: _status,
                                mav.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED: _resend}

    def _announce(self, shot: dict) -> None:
        self.tx.camera_image_captured_send(shot["time_boot_ms"], shot["time_utc"], 0, shot["lat"], shot["lon"],
                                           shot["alt"], shot["relative_alt"], shot["q"], shot["index"], 1,
                                           shot["file"].encode())

    def _shoot(self) -> None:
        v = self.v.model
        lat, lon, alt = self.v.geodetic()
        shot = {"time_boot_ms": self._boot_ms(), "time_utc": int(time.time() * 1e6), "lat": int(round(lat * 1e7)),
                "lon": int(round(lon * 1e7)), "alt": int(round(alt * 1000)),
                "relative_alt": int(round(v.altitude * 1000)), "q": attitude_quaternion(v.yaw, self.pitch),
                "index": self.count, "file": f"IMG_{self.v.sysid:02d}_{self.count:05d}.JPG"}
        self.count += 1
        self.captured.append(shot)
        self._announce(shot)

    def tick(self) -> None:
        """Heartbeat at 1 Hz and the photos that are due, in the vehicle's time."""
        t = self.v.model.t
        if self.distance > 0:
            # PX4's camera_trigger measures the distance on its local position estimate, where the photo's
            # position comes from too (on the vehicle's own track the gaps came 0.33 m short of 3 m)
            est = self.v.model.estimated
            here = (float(est[0]), float(est[1]))
            if self._last_shot_at is None:
                self._last_shot_at = here
            elif math.dist(here, self._last_shot_at) >= self.distance:
                self._last_shot_at = here
                self._shoot()
        if t - self.last_heartbeat >= 1.0:
            self.last_heartbeat = t
            self.tx.heartbeat_send(mav.MAV_TYPE_CAMERA, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        if t + 1e-9 >= self.next_t:
            self._shoot()
            if self.remaining:
                self.remaining -= 1
                if self.remaining == 0:
                    self.interval, self.next_t = 0.0, math.inf
                    return
            self.next_t = self.next_t + self.interval if self.interval > 0 else math.inf


_LEGACY_REQUESTS = {mav.MAV_CMD_REQUEST_CAMERA_INFORMATION: mav.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                    mav.MAV_CMD_REQUEST_CAMERA_SETTINGS: mav.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                    mav.MAV_CMD_REQUEST_STORAGE_INFORMATION: mav.MAVLINK_MSG_ID_STORAGE_INFORMATION,
                    mav.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS: mav.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS}
