"""One PX4-like multirotor: flight modes, arming, offboard and kinematics, in simulated time, no I/O.

Kinematics: the horizontal velocity response of mission.vehicle.response (time constant
TAU, TAU_VELOCITY to offboard velocity setpoints) towards the mode's velocity target, with
the acceleration limit MPC_ACC_HOR (tilt only, ACC_TILT, to offboard velocity setpoints)
and the speed limits MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN. The horizontal
response, the take-off spool-up and the failsafe without RC follow what the
real PX4 SITL (SIH) does in the same scripted session (tests/conformance.py). Positions are local
NED metres from the vehicle's home; the emulator turns them into WGS84.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mission.coverage.geometry import inside_polygon
from mission.vehicle.px4 import BRAKE_DELAY_S, FENCE_ACTIONS, OFFBOARD_LOSS_ACTIONS, Mode, defaults
from mission.vehicle.response import TAU, horizontal_step, velocity_loop

from .estimate import Estimate
from .mission_flight import MissionFlight

SPOOLUP_S = 2.5       # s from the take-off command to leaving the ground
TKO_RAMP_S = 4.0      # s over which the climb speed ramps up to MPC_TKO_SPEED
POS_GAIN = 1.0        # 1/s, position hold and position setpoints
HOVER_DRAIN = 1 / 1500.0   # battery fraction per second hovering (25 min)
SPEED_DRAIN = 1 / 60000.0  # extra per (m/s)^2 per second

# SET_POSITION_TARGET type_mask bits (set = ignore)
IGNORE_POS = 0b000000000111
IGNORE_VEL = 0b000000111000
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9


class Refused(Exception):
    """A command PX4 would refuse; ``result`` is the MAV_RESULT to answer with."""

    def __init__(self, result: int, why: str):
        super().__init__(why)
        self.result = result


DENIED, TEMPORARILY_REJECTED = 2, 1


@dataclass
class Setpoint:
    t: float
    pos: np.ndarray | None      # NED, m (local frame)
    vel: np.ndarray | None      # NED, m/s (local frame)


@dataclass
class SetpointStats:
    """Setpoint stream as the vehicle saw it (simulated time)."""

    count: int = 0                  # setpoints received
    max_gap: float = 0.0            # s: the longest silence between two of them ...
    max_gap_offboard: float = 0.0   # ... and the longest while in offboard (what PX4's offboard loss watches)
    last_t: float | None = None
    gaps: list = field(default_factory=list)
    recent: deque = field(default_factory=lambda: deque(maxlen=400))   # (t, vn, ve, vd) of the last ones


CRITICAL, INFO = 2, 6      # MAV_SEVERITY of PX4's messages (measured: refusals 2, the rest 6)


class Vehicle:
    def __init__(self, sysid: int, params: dict[str, float] | None = None, seed: int = 0):
        """``seed``: the draw of its estimator's errors (sim.estimate); 0, the default, is the same draw for a
        system id every time, so emulated flights repeat."""
        self.sysid = sysid
        self.params = defaults()
        self.params["MAV_SYS_ID"] = sysid
        if params:
            self.params.update(params)
        self.t = 0.0
        self.pos = np.zeros(3)        # NED from where it started
        self.home_ned = np.zeros(3)   # where PX4 holds home in that frame (its estimate where it was set)
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.armed = False
        self.mode = Mode.HOLD
        self.landed = True
        self.battery = 1.0
        self.gps_ok = True
        self.gps_lost_t: float | None = None   # lost in the air: the estimate dead-reckons on (positions go on)
        self.hold_point = np.zeros(3)
        self.takeoff_alt = 0.0
        self.setpoint: Setpoint | None = None
        self.rc = False               # no RC transmitter: PX4 turns Position/Altitude fallbacks into RTL
        self._takeoff_t0 = 0.0
        self._vint = np.zeros((1, 2))      # the slow part of the horizontal velocity response
        self.stats = SetpointStats()
        self.estimate = Estimate(sysid, seed)
        self.not_ready = {"arm": 0, "offboard": 0}   # requests to refuse or ignore before it takes them (tests)
        self._landed_since: float | None = 0.0
        self._airborne_t = 0.0                  # when it last left the ground
        self._armed_at = 0.0
        self._flew = False
        self._rtl_phase = 0
        self._rtl_alt = 0.0
        self._tko_climb = True
        self._tko_target: tuple[float, float] | None = None
        self.events: list[tuple[float, str]] = []
        self.texts: deque = deque(maxlen=50)     # (severity, text) for STATUSTEXT, worded as PX4 words them
        self.home_amsl: float | None = None     # for the RTL message (the emulator sets it)
        self.fence: np.ndarray | None = None    # inclusion polygon (K, 2), north/east metres from home
        self.mission = MissionFlight()           # the mission uploaded to it, flown in Mode.MISSION
        self._outside = False                   # breached and not back inside yet (one action per breach)

    # -- state -------------------------------------------------------------
    @property
    def altitude(self) -> float:
        return -self.pos[2]

    @property
    def estimated(self) -> np.ndarray:
        """Where its estimator puts it (NED from where it started): what it reports and what its position loops
        hold, as PX4's do. In height a mission and offboard position setpoints fly the estimate too
        (``reported_altitude``); the other modes hold the vehicle's own height, the reported one wandering
        off it (not measured on SIH apart from those two)."""
        return np.array([self.pos[0] + self.estimate.north_east[0], self.pos[1] + self.estimate.north_east[1],
                         self.pos[2]])

    @property
    def reported_altitude(self) -> float:
        """The height above home the vehicle reports in LOCAL_POSITION_NED (its estimate)."""
        return self.altitude + self.estimate.local

    @property
    def reported(self) -> np.ndarray:
        """Its estimate in height too (NED): LOCAL_POSITION_NED's x, y, z, and what PX4 holds on position
        setpoints and sets home at."""
        est = self.estimated
        est[2] = -self.reported_altitude
        return est

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing."""
        if self.landed:
            return 1
        if self.mode is Mode.TAKEOFF:
            return 3
        if self.mode is Mode.LAND or (self.mode is Mode.RTL and self._rtl_phase == 2):
            return 4
        return 2

    def note(self, what: str) -> None:
        self.events.append((self.t, what))

    def say(self, severity: int, text: str) -> None:
        """What PX4 tells the operator (STATUSTEXT), e.g. "Armed by external command"."""
        self.texts.append((severity, text))

    def said(self) -> list[tuple[int, str]]:
        """What was said since the last call, oldest first (for the link that sends it as STATUSTEXT)."""
        out = list(self.texts)
        self.texts.clear()
        return out

    def _set_mode(self, mode: Mode, why: str = "") -> None:
        if mode is not self.mode:
            self.mode = mode
            self.hold_point = self.estimated
            if mode in (Mode.HOLD, Mode.LAND, Mode.RTL) and not self.landed:
                vh = self.vel[:2]
                self.hold_point[:2] += vh * (BRAKE_DELAY_S + float(np.hypot(*vh)) / (2 * self.params["MPC_ACC_HOR"]))
            if mode is Mode.MISSION:
                self.mission.enter(self.estimated[:2], self.vel[:2])
            self._rtl_phase = 0
            self._rtl_alt = 0.0
            self.note(f"mode {mode.name}" + (f" ({why})" if why else ""))

    def armable(self) -> str | None:
        """None when arming is allowed, else the reason PX4 would give."""
        if not self.gps_ok:
            return "no GPS fix"
        if self.battery < self.params["BAT_CRIT_THR"]:
            return "battery critical"
        if not self.landed:
            return "not landed"
        return None

    # -- commands ----------------------------------------------------------
    def arm(self, force: bool = False) -> None:
        if self.armed:
            return
        if self.not_ready["arm"] > 0:            # an autopilot whose checks have not passed yet (tests)
            self.not_ready["arm"] -= 1
            raise Refused(TEMPORARILY_REJECTED, "arming temporarily rejected: not ready yet")
        why = None if force else self.armable()
        if why:
            self.say(CRITICAL, f"Arming denied: {why}")
            raise Refused(DENIED, f"arming denied: {why}")
        self.armed = True
        self._armed_at = self.t
        self._flew = False
        self._set_home()
        self.note("armed")
        self.say(INFO, "Armed by external command")

    def _set_home(self) -> None:
        """PX4 sets home where its estimate puts the vehicle (commander's HomePosition::setHomePosition)."""
        self.home_ned = self.reported
        self.estimate.home_set()

    def _home_moved(self) -> bool:
        """Landed and disarmed, PX4 sets home again once the vehicle is more than 1 m across or 1.5 m up or
        down from it (HomePosition's kMinHomePositionChangeEPH/EPV; PX4 SIH set it 25 m away at disarming)."""
        d = self.reported - self.home_ned
        return bool(np.hypot(d[0], d[1]) > 1.0 or abs(d[2]) > 1.5)

    def disarm(self, force: bool = False, why: str = "external command") -> None:
        if not self.landed and not force:
            self.say(CRITICAL, "Disarming denied: not landed")
            raise Refused(DENIED, "disarming denied: in air")
        self.armed = False
        self.vel[:] = 0
        self._set_mode(Mode.HOLD)
        self.note("disarmed")
        self.say(INFO, f"Disarmed by {why}")

    def takeoff(self, alt_rel: float | None = None, target_ne: tuple[float, float] | None = None) -> None:
        """PX4's rules: no target (NaN) is MIS_TAKEOFF_ALT above the vehicle; a target at or below it climbs not."""
        if not self.armed:
            raise Refused(DENIED, "takeoff denied: disarmed")
        if not self.gps_ok:
            raise Refused(DENIED, "takeoff denied: no GPS")
        if alt_rel is None or not math.isfinite(alt_rel):
            self.takeoff_alt = self.altitude + self.params["MIS_TAKEOFF_ALT"]
            self.say(INFO, f"Using default takeoff altitude: {self.params['MIS_TAKEOFF_ALT']:.1f} m")
        else:
            self.takeoff_alt = alt_rel
        self._tko_climb = self.takeoff_alt > self.altitude + 0.05
        if not self._tko_climb:
            self.say(CRITICAL, "Already higher than takeoff altitude")
        self._takeoff_t0 = self.t
        self._set_mode(Mode.TAKEOFF)
        self._tko_target = target_ne

    def take_over(self) -> None:
        """A pilot's RC switch to Position: the vehicle holds where it is, as a pilot holding the sticks."""
        if self.armed and not self.landed:
            self._set_mode(Mode.POSCTL, "RC takeover")

    def land(self) -> None:
        self._set_mode(Mode.LAND)

    def return_home(self) -> None:
        self._set_mode(Mode.RTL)

    def request_mode(self, mode: Mode) -> None:
        if mode is Mode.OFFBOARD and self.not_ready["offboard"] > 0:
            self.not_ready["offboard"] -= 1      # accepted, and then not entered (seen on PX4 SITL, 1 run in 3)
            return
        if mode is Mode.OFFBOARD and self.armed and not self.setpoints_streaming():
            # disarmed, PX4 (SIH, measured) accepts OFFBOARD without a stream; armed it needs one
            raise Refused(TEMPORARILY_REJECTED, "offboard denied: no setpoint stream")
        if mode is Mode.TAKEOFF:
            self.takeoff()
            return
        if mode in (Mode.RTL, Mode.LAND) and self.landed and not self.armed:
            raise Refused(DENIED, f"{mode.name} denied: landed and disarmed")
        if mode is Mode.MISSION and self.mission.last_waypoint() is None:
            raise Refused(DENIED, "Mission rejected: no valid mission")
        self._set_mode(mode, "commanded")

    def setpoints_streaming(self) -> bool:
        """PX4's offboard condition: the setpoint signal is alive, i.e. one arrived within the last
        0.5 s (a stream above 2 Hz). Like PX4 it does not ask for a history, so the usual client
        pattern (set one setpoint, start offboard; the client then streams) is accepted."""
        last = self.stats.last_t
        return last is not None and self.t - last < 0.5

    def offboard_setpoint(self, frame: int, type_mask: int, pos: Sequence[float], vel: Sequence[float]) -> None:
        """SET_POSITION_TARGET_LOCAL_NED; body frames are turned by the current yaw."""
        if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            raise Refused(DENIED, f"frame {frame} unsupported")
        p = None if type_mask & IGNORE_POS == IGNORE_POS else np.asarray(pos, float)
        v = None if type_mask & IGNORE_VEL == IGNORE_VEL else np.asarray(vel, float)
        if p is not None and not np.all(np.isfinite(p)):
            p = None
        if v is not None and not np.all(np.isfinite(v)):
            v = None
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            v = rot @ v if v is not None else None
            p = rot @ p if p is not None else None
        if p is not None and frame != FRAME_LOCAL_NED:
            p = self.estimated + p
        st = self.stats
        if st.last_t is not None:
            gap = self.t - st.last_t
            st.max_gap = max(st.max_gap, gap)
            if self.mode is Mode.OFFBOARD:
                st.max_gap_offboard = max(st.max_gap_offboard, gap)
                st.gaps.append(gap)
        st.last_t = self.t
        st.count += 1
        st.recent.append((self.t, *(v if v is not None else (math.nan,) * 3)))
        self.setpoint = Setpoint(self.t, p, v)

    # -- simulation ----------------------------------------------------------
    def step(self, dt: float) -> None:
        self.t += dt
        P = self.params
        if self.mode is Mode.OFFBOARD and self.armed and \
                (self.setpoint is None or self.t - self.setpoint.t > P["COM_OF_LOSS_T"]):
            action = OFFBOARD_LOSS_ACTIONS.get(int(P["COM_OBL_RC_ACT"]), Mode.POSCTL)
            if action in (Mode.POSCTL, Mode.ALTCTL) and not self.rc:
                action = Mode.RTL                  # as PX4 does without RC (measured)
            self._set_mode(action, "offboard lost")
        if self.armed and self.landed and not self._flew and self.mode not in (Mode.TAKEOFF, Mode.OFFBOARD) \
                and self.t - self._armed_at > P["COM_DISARM_PRFLT"]:
            self.disarm(why="auto preflight disarming")
            self.note("auto-disarm before takeoff")
        if self.armed:
            target = self._velocity_target(dt)
        else:                                    # motors off (flight termination): it comes down
            target = np.array([0.0, 0.0, 0.0 if self.landed else P["MPC_Z_VEL_MAX_DN"]])
        self._respond(target, dt)
        self.pos += self.vel * dt
        self._ground(dt)
        if self.landed and not self.armed and self._home_moved():
            self._set_home()
        self.estimate.step(dt, 0.0 if self.landed else math.hypot(self.vel[0], self.vel[1]),
                           None if self.landed else self.t - self._airborne_t)
        self._check_fence()
        speed2 = float(self.vel @ self.vel)
        if self.armed:
            self.battery = max(0.0, self.battery - dt * (HOVER_DRAIN + SPEED_DRAIN * speed2))
        if abs(self.vel[0]) + abs(self.vel[1]) > 0.3:
            self.yaw = math.atan2(self.vel[1], self.vel[0])

    def _check_fence(self) -> None:
        """PX4's geofence: leaving the uploaded inclusion polygon in flight triggers GF_ACTION once (none,
        warning, Hold, Return, flight termination, Land); being back inside re-arms it. Measured on PX4 SIH
        (GF_PREDICT 0): crossing the fence east at 3 m/s in offboard, it switches to Hold and stops 3.3 m past, saying
        "Geofence: approaching or outside geofence" and "Failsafe activated" (severity 2)."""
        if self.fence is None or not self.armed or self.landed:
            return
        if inside_polygon(self.fence, self.estimated[:2]):
            self._outside = False
            return
        if self._outside:
            return
        self._outside = True
        action = int(self.params["GF_ACTION"])
        if action == 0:
            return
        self.say(CRITICAL, "Geofence: approaching or outside geofence")
        self.note("geofence breach")
        if action == 4:
            self.disarm(force=True, why="flight termination")
        elif action in FENCE_ACTIONS:
            self._set_mode(FENCE_ACTIONS[action], "geofence breach")
        if action != 1:
            self.say(CRITICAL, "Failsafe activated")        # PX4's words after the breach message (measured)

    def _hold(self, point: np.ndarray) -> np.ndarray:
        return POS_GAIN * (point - self.estimated)

    def _velocity_target(self, dt: float) -> np.ndarray:
        P = self.params
        m = self.mode
        if m is Mode.TAKEOFF:
            v = self._hold(self.hold_point)
            if not self._tko_climb:               # "Already higher than takeoff altitude": it stays put
                return v
            since = self.t - self._takeoff_t0 - SPOOLUP_S
            v[2] = -P["MPC_TKO_SPEED"] * min(1.0, max(0.0, since) / TKO_RAMP_S)
            if self.altitude >= self.takeoff_alt - P["NAV_MC_ALT_RAD"]:
                # PX4 ends Takeoff within NAV_MC_ALT_RAD of its target (SIH: 0.26-0.86 m below a 10 m one in 12
                # take-offs, then Loiter) and climbs the rest in Hold, slowing down: 4.44 m to 4.92 m in 2.3 s
                # after a 5 m one, where the emulator ran on 0.3 m past it
                self._set_mode(Mode.HOLD, "takeoff done")
                self.hold_point[2] = -self.takeoff_alt
                if self._tko_target is not None:       # then to the take-off target's position, as PX4 does
                    self.hold_point[:2] = self._tko_target
                    self._tko_target = None
                v = self._hold(self.hold_point)
            return v
        if m is Mode.LAND:
            v = self._hold(self.hold_point)
            v[2] = P["MPC_LAND_SPEED"]
            return v
        if m is Mode.RTL:
            return self._rtl()
        if m is Mode.MISSION:
            # PX4 flies its estimate to the items' altitudes (relative ones above home as it corrects it)
            to = self.mission.velocity(self.estimated[:2], self.reported_altitude, P, dt, self.estimate.home_shift)
            if to is not None:
                return to
            if self.mission.complete:                  # done: PX4 holds where it is (measured on SIH)
                self.say(INFO, "Mission finished, loitering")
                self._set_mode(Mode.HOLD, "mission finished")
        if m is Mode.OFFBOARD and self.setpoint is not None:
            sp = self.setpoint
            v = np.zeros(3) if sp.vel is None else sp.vel.copy()
            if sp.pos is not None:            # PX4 holds its estimate there, in height too (the reported height
                v += POS_GAIN * (sp.pos - self.reported)     # of SIH on trajectory setpoints: within 0.5 m 99-100 %)
            return v
        return self._hold(self.hold_point)       # HOLD, POSCTL, ALTCTL, READY

    def return_altitude(self) -> float:
        """PX4's RTL: within RTL_MIN_DIST of home it returns at the altitude it has, else at RTL_RETURN_ALT or
        higher (measured on PX4 SIH from a 2.5 m hover: "start return at 491 m (4 m above destination)")."""
        P = self.params
        if float(np.hypot(*(self.estimated[:2] - self.home_ned[:2]))) < P["RTL_MIN_DIST"]:
            return self.altitude
        return max(P["RTL_RETURN_ALT"], self.altitude)

    def _rtl(self) -> np.ndarray:
        P = self.params
        if self._rtl_phase == 0:                  # climb to the return altitude
            if self._rtl_alt <= 0.0:
                self._rtl_alt = self.return_altitude()
                home_amsl = self.home_amsl if self.home_amsl is not None else 0.0
                self.say(INFO, f"RTL: start return at {home_amsl + self._rtl_alt:.0f} m "
                               f"({self._rtl_alt:.0f} m above destination)")
            ret = self._rtl_alt
            v = self._hold(np.array([self.hold_point[0], self.hold_point[1], -ret]))
            v[2] = -P["MPC_Z_VEL_MAX_UP"] if self.altitude < ret - 0.3 else 0.0
            if self.altitude >= ret - 0.3:
                self._rtl_phase = 1
                self.hold_point = self.estimated
            return v
        if self._rtl_phase == 1:                  # fly home at cruise speed
            d = self.home_ned[:2] - self.estimated[:2]
            dist = float(np.hypot(*d))
            v = np.zeros(3)
            v[:2] = d / max(dist, 1e-9) * min(P["MPC_XY_CRUISE"], POS_GAIN * dist)
            v[2] = POS_GAIN * (self.hold_point[2] - self.pos[2])
            if dist < 0.5:
                self._rtl_phase = 2
                self.hold_point = np.array([*self.home_ned[:2], self.pos[2]])
                self.say(INFO, "RTL: land at destination")
            return v
        v = self._hold(self.hold_point)           # descend and land
        v[2] = P["MPC_LAND_SPEED"] if self.altitude < 5 else P["MPC_Z_VEL_MAX_DN"]
        return v

    def _respond(self, target: np.ndarray, dt: float) -> None:
        P = self.params
        sp = self.setpoint
        # PX4 SIH's velocity loop lags (mission.vehicle.response) where nothing closes the position: velocity-only
        # setpoints, and a mission's trajectory, which its position loop follows and slows to the lag
        offboard_velocity = not self.landed and self.mode is Mode.OFFBOARD and sp is not None and sp.pos is None
        velocity_only = offboard_velocity or (not self.landed and self.mode is Mode.MISSION)
        tau, acc = velocity_loop(offboard_velocity, P["MPC_ACC_HOR"])
        horizontal_step(self.vel[:2].reshape(1, 2), self._vint, np.ascontiguousarray(target[:2]).reshape(1, 2), dt,
                        acc, P["MPC_XY_VEL_MAX"], velocity_only, tau)
        vz = min(max(target[2], -P["MPC_Z_VEL_MAX_UP"]), P["MPC_Z_VEL_MAX_DN"])
        self.vel[2] += (vz - self.vel[2]) * min(1.0, dt / TAU)

    def _ground(self, dt: float) -> None:
        if self.pos[2] >= 0.0:
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
            if not self.landed and (self.mode in (Mode.LAND, Mode.RTL) or not self.armed):
                self.landed = True
                self._landed_since = self.t
                self.vel[:] = 0
                self.note("landed")
                self.say(INFO, "Landing detected")
            if self.landed:
                self.vel[:2] = 0
                if self.armed and self.mode in (Mode.LAND, Mode.RTL) and \
                        self.t - (self._landed_since or self.t) >= self.params["COM_DISARM_LAND"]:
                    self.disarm(why="landing")
        elif self.landed and self.pos[2] < -0.05:
            self.landed = False
            self._flew = True
            self._airborne_t = self.t
            self._landed_since = None
            self.note("airborne")
            self.say(INFO, "Takeoff detected")
