"""The filtered velocities out to the autopilots, as velocity or trajectory setpoints (flight.setpoint).

Trajectory setpoints carry each vehicle's reference forward by its velocity, so the reference only ever goes
where the safety filter sent it, kept within ``leash`` of where the vehicle will be; the autopilot's position
loop closes the lag and holds z_c itself. Velocity setpoints hold z_c with a vertical P-loop on the height.
To an autopilot whose velocity loop falls short (PX4), on a plan's lanes and, with flight.velocity_correction,
off them, they are what its loop turns into the filtered velocity (mission.vehicle.response.VelocityInverse),
so the vehicle flies it: PX4 SIH flew the orchard's lanes at 4.6 m/s mid-lane as they were, and at 5.00-5.03 m/s
inverted (10 % of J0 at 1.12x the simulated time, against 1.21x). The planner predicts the lanes so
(OffboardResponse.on_lanes). Off the lanes the inversion stays a choice: what it does at the flight box's edge
and around a silent vehicle's obstacle is not solved (README).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mission.config import FlightConfig
from mission.frames import FieldFrame, geodetic_to_enu
from mission.vehicle.response import VelocityInverse

from .crew import Member
from .link import Target, clock

RESTART_S = 0.5          # s without a velocity setpoint sent: PX4's velocity loop is followed afresh
SENT_CAP = 2.0           # a corrected velocity setpoint is at most this many times u_max
POSITION_GAIN = 1.0      # 1/s: the autopilot's position loop on a trajectory setpoint (PX4 MPC_XY_P 0.95, the
                         # emulator 1.0; the larger bounds the speed for both)


class Steering:
    def __init__(self, frame: FieldFrame, settings: FlightConfig, z_c: float, u_max: float):
        self.frame, self.s, self.z_c, self.u_max = frame, settings, z_c, u_max

    def send(self, members: list[Member], u: np.ndarray, dt: float, lanes: bool = False) -> None:
        """Each member's filtered field-frame velocity ``u`` (a row each), for a tick of ``dt``; ``lanes``: a
        plan's lanes are being flown (velocity setpoints through PX4's velocity loop inverted: see the module's
        docstring)."""
        ne = self.frame.velocity_to_ned(u)
        invert = lanes or self.s.velocity_correction
        for mb, uf, (vn, ve) in zip(members, u, ne):
            local = self._local(mb)
            if local is None:
                vd = -float(np.clip(self.s.z_gain * (self.z_c - mb.st.height), -self.s.vz_max, self.s.vz_max))
                if mb.st.family.velocity_lags:
                    vn, ve = self.frame.velocity_to_ned(self._corrected(mb, uf, dt, invert)[None, :])[0]
                mb.link.set_velocity(float(vn), float(ve), vd)
                continue
            # where the vehicle is now: its report carried on over the report's age
            anchor = mb.p + mb.v * max(0.0, clock() - mb.st.position_wall)
            mb.ref = anchor + self._lead((anchor if mb.ref is None else mb.ref) + uf * dt - anchor, uf)
            mb.link.set_target(Target((float(vn), float(ve), 0.0), local(mb.ref)))

    def stop(self, mb: Member) -> None:
        """Brake to a stop: at the point where braking at brake_decel ends (trajectory), or zero velocity."""
        local = self._local(mb)
        mb.velocity_loop = None          # a stop is one setpoint, held: what follows starts afresh
        if local is None:
            mb.link.set_velocity(0.0, 0.0, 0.0)
            return
        mb.read(self.frame)
        speed = float(np.hypot(*mb.v))
        mb.ref = mb.p + mb.v * speed / (2.0 * self.s.brake_decel)
        mb.link.set_target(Target((0.0, 0.0, 0.0), local(mb.ref)))

    def _corrected(self, mb: Member, u: np.ndarray, dt: float, invert: bool) -> np.ndarray:
        """The velocity setpoint for ``u``, through the vehicle's velocity loop inverted (``invert``) or as it is,
        its integral followed either way; followed afresh when the bridge has not streamed velocities to it for a
        while (a mission flown, a stop held: position-controlled modes close their own error)."""
        now = clock()
        if mb.velocity_loop is None or now - mb.sent_wall > RESTART_S:
            mb.velocity_loop = VelocityInverse()
        mb.sent_wall = now
        return mb.velocity_loop.correct(u, mb.v, dt, SENT_CAP * self.u_max, invert)

    def _lead(self, lead: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The reference's lead on the vehicle, cut to ``leash`` and so that the autopilot's velocity setpoint
        (u fed forward plus POSITION_GAIN times the lead) stays within u_max."""
        d = float(np.hypot(*lead))
        if d > self.s.leash:
            lead = lead * (self.s.leash / d)
        k = POSITION_GAIN * lead
        kk, uk, room = float(k @ k), float(u @ k), self.u_max ** 2 - float(u @ u)
        if kk > 0.0 and float((u + k) @ (u + k)) > self.u_max ** 2:
            lead = lead * max(0.0, (-uk + np.sqrt(max(uk * uk + kk * room, 0.0))) / kk)
        return lead

    def _local(self, mb: Member) -> Callable[[np.ndarray], tuple[float, float, float]] | None:
        """Field xy -> the vehicle's own local NED position at z_c, for trajectory setpoints (None: velocity
        setpoints, by choice, for an autopilot flown with velocity ones only, or while the vehicle has not said
        where home is in its local frame)."""
        st = mb.st
        if self.s.setpoint != "trajectory" or not st.family.trajectory_setpoints or st.home is None \
                or st.home_local is None:
            return None
        if mb.to_local is None or mb.to_local[0] != (st.home, st.home_local):
            # the field and the vehicle's local frame are tangent planes metres apart: one affine map (mm over
            # a kilometre), from three points through the geodetic frame
            pts = np.array([(0.0, 0.0), (100.0, 0.0), (0.0, 100.0)])
            geo = [self.frame.to_geodetic(x, y, 0.0) for x, y in pts]
            en = np.array([geodetic_to_enu(lat, lon, alt, st.home)[:2] for lat, lon, alt in geo])
            ne = en[:, ::-1] + np.array(st.home_local[:2])
            mb.to_local = ((st.home, st.home_local), ne[0], (ne[1:] - ne[0]).T / 100.0)
        _, b, A = mb.to_local
        z_sp = st.home_local[2] + st.z_resets - self.z_c

        def to_local(xy: np.ndarray) -> tuple[float, float, float]:
            n, e = b + A @ xy
            return float(n), float(e), z_sp
        return to_local
