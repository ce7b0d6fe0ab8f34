"""What a PX4-like vehicle reports, as MAVLink field dicts: one source for the UDP emulator and the in-memory link.

``message(model, home, msg_id)`` gives (name, fields) exactly as the wire
message would carry them (integers scaled as MAVLink scales them), so the
emulator packs it and the in-memory link hands it to the bridge's state as a
received message. Stream rates and fault times are kept here too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

from mission.frames import enu_to_geodetic
from mission.vehicle.px4 import Mode

from .vehicle import Vehicle

# PX4-like default stream rates (Hz); SET_MESSAGE_INTERVAL changes them
DEFAULT_RATES = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
GPS_FAILSAFE_S = 5.5   # s from a GPS lost in the air to PX4's failsafe landing (SIH, SIM_GPS_USED 0: 5.6 s)
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
           | mav.MAV_SYS_STATUS_PREARM_CHECK)


@dataclass
class Faults:
    """Per-vehicle fault injection (probabilities per packet; times in simulated seconds)."""

    loss_in: float = 0.0
    loss_out: float = 0.0
    latency: float = 0.0
    silent_at: float | None = None
    silent_for: float | None = None         # s the silence lasts (None: for good)
    gps_loss_at: float | None = None
    low_battery_at: float | None = None
    rc_takeover_at: float | None = None     # a pilot switches to Position on the RC and holds the vehicle
    gps_failsafe: bool = False              # PX4's failsafe for a GPS lost in the air has acted


    def silent(self, t: float) -> bool:
        return self.silent_at is not None and self.silent_at <= t < self.silent_at + (self.silent_for or math.inf)

    def apply(self, v: Vehicle) -> None:
        """The timed faults that act on the vehicle itself (GPS loss lands it, as PX4's failsafe does)."""
        if self.gps_loss_at is not None and v.t >= self.gps_loss_at and v.gps_ok:
            v.gps_ok = False
            v.note("GPS lost")
            if not v.landed:
                v.gps_lost_t = v.t
        if v.gps_lost_t is not None and not self.gps_failsafe and v.t - v.gps_lost_t >= GPS_FAILSAFE_S:
            self.gps_failsafe = True     # the estimate timed out: PX4's failsafe descends where it is
            if not v.landed:
                v.say(mav.MAV_SEVERITY_CRITICAL, "Failsafe activated")
                v.land()
        if self.rc_takeover_at is not None and v.t >= self.rc_takeover_at:
            v.rc = True
            v.take_over()
            self.rc_takeover_at = None
        if self.low_battery_at is not None and v.t >= self.low_battery_at:
            v.battery = min(v.battery, v.params["BAT_LOW_THR"] - 0.01)
            self.low_battery_at = None


class Streams:
    """Message rates (SET_MESSAGE_INTERVAL) and when each message is next due, in simulated time."""

    def __init__(self) -> None:
        self.rates = dict(DEFAULT_RATES)
        self._due = {m: 0.0 for m in self.rates}

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> None:
        if interval_us < 0:
            self.rates[msg_id] = 0.0
        elif interval_us == 0:
            self.rates[msg_id] = DEFAULT_RATES.get(msg_id, 0.0)
        else:
            self.rates[msg_id] = 1e6 / interval_us
        self._due[msg_id] = now

    def due(self, now: float) -> list[int]:
        out = []
        for msg_id, hz in self.rates.items():
            if hz > 0 and now >= self._due.get(msg_id, 0.0):
                out.append(msg_id)
                self._due[msg_id] = max(self._due.get(msg_id, 0.0) + 1.0 / hz, now)
        return out


def geodetic(v: Vehicle, home: tuple[float, float, float]) -> tuple[float, float, float]:
    """Where the vehicle's global estimate says it is: its local estimate moved to the origin, as PX4's is."""
    n, e, _ = v.estimated
    return enu_to_geodetic(float(e), float(n), v.reported_altitude, home)


def home_up(v: Vehicle) -> float:
    """m home is above the origin in the estimate, as PX4 corrects it for 120 s after take-off (sim.estimate)."""
    return -float(v.home_ned[2]) + v.estimate.home_shift


def message(v: Vehicle, home: tuple[float, float, float], msg_id: int) -> tuple[str, dict] | None:
    """(MAVLink message name, fields) of a telemetry message, or None when the vehicle has nothing to say."""
    tb = int(v.t * 1000)
    if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
        status = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
        return "HEARTBEAT", {"type": mav.MAV_TYPE_HEXAROTOR, "autopilot": mav.MAV_AUTOPILOT_PX4, "base_mode": base,
                             "custom_mode": v.mode.custom_mode, "system_status": status}
    if msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
        health = SENSORS
        if not v.gps_ok:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
        if v.armable() is not None and not v.armed:
            health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
        present = SENSORS & ~mav.MAV_SYS_STATUS_PREARM_CHECK      # PX4 reports pre-arm in "health" only
        return "SYS_STATUS", {
            "onboard_control_sensors_present": present, "onboard_control_sensors_enabled": present,
            "onboard_control_sensors_health": health, "load": 300,
            "voltage_battery": int(1000 * (14.0 + 2.8 * v.battery)),
            "current_battery": 1200 if v.armed else 50, "battery_remaining": int(round(100 * v.battery)),
            "drop_rate_comm": 0, "errors_comm": 0, "errors_count1": 0, "errors_count2": 0, "errors_count3": 0,
            "errors_count4": 0}
    if msg_id == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
        lat, lon, alt = geodetic(v, home)
        alt += v.estimate.global_offset                 # the GNSS altitude, off the estimate's
        fix, sats = (3, 12) if v.gps_ok else (0, 0)
        return "GPS_RAW_INT", {"time_usec": int(v.t * 1e6), "fix_type": fix, "lat": int(lat * 1e7),
                               "lon": int(lon * 1e7), "alt": int(alt * 1000), "eph": 80, "epv": 120,
                               "vel": int(100 * math.hypot(v.vel[0], v.vel[1])),
                               "cog": int(math.degrees(v.yaw) % 360 * 100), "satellites_visible": sats}
    if msg_id == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        if not v.gps_ok and v.gps_lost_t is None:
            return None
        lat, lon, alt = geodetic(v, home)
        vn, ve, vd = (int(round(100 * x)) for x in v.vel)
        return "GLOBAL_POSITION_INT", {"time_boot_ms": tb, "lat": int(round(lat * 1e7)), "lon": int(round(lon * 1e7)),
                                       "alt": int(round(alt * 1000)),
                                       "relative_alt": int(round((alt - home[2] - home_up(v)
                                                                  + v.estimate.global_offset) * 1000)),
                                       "vx": vn, "vy": ve, "vz": vd, "hdg": int(math.degrees(v.yaw) % 360 * 100)}
    if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        x, y, z = map(float, v.reported)
        vx, vy, vz = map(float, v.vel)
        return "LOCAL_POSITION_NED", {"time_boot_ms": tb, "x": x, "y": y, "z": z, "vx": vx, "vy": vy, "vz": vz}
    if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
        return "ATTITUDE", {"time_boot_ms": tb, "roll": 0.0, "pitch": 0.0, "yaw": float(v.yaw), "rollspeed": 0.0,
                            "pitchspeed": 0.0, "yawspeed": 0.0}
    if msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return "EXTENDED_SYS_STATE", {"vtol_state": mav.MAV_VTOL_STATE_UNDEFINED, "landed_state": v.landed_state}
    if msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
        n, e, d = map(float, v.home_ned)
        gnss = v.estimate.global_offset if v.estimate.home_from_gnss else 0.0    # before the first arming
        lat, lon, alt = enu_to_geodetic(e, n, home_up(v) + gnss, home)
        z = d - v.estimate.home_shift              # PX4's correction moves home's local z with its altitude
        return "HOME_POSITION", {"latitude": int(round(lat * 1e7)), "longitude": int(round(lon * 1e7)),
                                 "altitude": int(round(alt * 1000)), "x": n, "y": e, "z": z,
                                 "q": [1.0, 0.0, 0.0, 0.0], "approach_x": 0.0, "approach_y": 0.0, "approach_z": 0.0,
                                 "time_usec": int(v.t * 1e6)}
    if msg_id == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
        cells = [int(1000 * (3.5 + 0.7 * v.battery))] * 4 + [65535] * 6
        return "BATTERY_STATUS", {"id": 0, "battery_function": mav.MAV_BATTERY_FUNCTION_ALL,
                                  "type": mav.MAV_BATTERY_TYPE_LIPO, "temperature": 2500, "voltages": cells,
                                  "current_battery": 1200 if v.armed else 50, "current_consumed": -1,
                                  "energy_consumed": -1, "battery_remaining": int(round(100 * v.battery))}
    if msg_id == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
        fl = v.mission
        return "MISSION_CURRENT", {"seq": min(fl.seq, max(len(fl.steps) - 1, 0)), "total": len(fl.steps) or 65535,
                                   "mission_state": fl.state, "mission_mode": 1 if v.mode is Mode.MISSION else 2}
    return None
