"""A mission flown by the emulated vehicle itself (AUTO.MISSION), as PX4 flies a multicopter's waypoints.

Items are kept as uploaded (their seq is MISSION_CURRENT's). DO_CHANGE_SPEED sets the ground speed (PX4's
MPC_XY_CRUISE until then). Between waypoints PX4 (src/lib/motion_planning/PositionSmoothing.cpp and
TrajectoryConstraints.hpp) flies a jerk-limited trajectory (MPC_JERK_AUTO, MPC_ACC_HOR) towards the waypoint at
the speed from which it can still slow down to the speed its turn allows (a circle through the acceptance
radius at MPC_XY_TRAJ_P times MPC_ACC_HOR), steering on an L1 point 5 m ahead on the leg while turning; the
trajectory's clock slows as the vehicle falls behind it (by the lag over MPC_XY_ERR_MAX), and the vehicle
follows it with its position loop (MPC_XY_P) and the trajectory's velocity fed forward. A waypoint is reached
within its acceptance radius (param 2, else NAV_ACC_RAD) and NAV_MC_ALT_RAD of its altitude. Every item is
reported reached (the speed change too), as PX4 does; after the last one PX4 says "Mission finished,
loitering" and switches to Hold (measured on SIH), and so does the vehicle (sim.vehicle).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

L1_M = 5.0            # PX4's look-ahead on the leg while turning (PositionSmoothing::_getL1Point)


def speed_to_stop(jerk: float, acc: float, dist: float, final: float) -> float:
    """The highest speed from which a jerk- and acceleration-limited trajectory slows to ``final`` within
    ``dist``, as PX4 bounds it (computeMaxSpeedFromDistance: a constant deceleration after 2 acc / jerk)."""
    b = 4.0 * acc * acc / jerk
    c = -2.0 * acc * dist - final * final
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final)


@dataclass
class Step:
    """One uploaded item as the vehicle flies it: its command, params 1-4, north/east from home and the
    altitude above home."""

    command: int
    params: tuple[float, float, float, float]
    ne: np.ndarray
    alt: float


@dataclass
class MissionFlight:
    steps: list[Step] = field(default_factory=list)
    seq: int = 0
    speed: float | None = None            # m/s set by DO_CHANGE_SPEED (None: MPC_XY_CRUISE)
    reached: deque = field(default_factory=deque)     # seqs reached, for MISSION_ITEM_REACHED
    complete: bool = False
    # the trajectory PX4 generates and the vehicle follows: position, velocity, acceleration (north, east)
    traj: np.ndarray = field(default_factory=lambda: np.zeros((3, 2)))
    leg_from: np.ndarray = field(default_factory=lambda: np.zeros(2))   # where the current leg starts
    _speed_held: float = 0.0              # the speed limit before a turn, kept through it (as PX4 does)

    def load(self, steps: list[Step]) -> None:
        self.steps, self.seq, self.speed, self.complete = steps, 0, None, False
        self.reached.clear()

    def enter(self, here: np.ndarray, vel: np.ndarray) -> None:
        """The vehicle switches into the mission at ``here`` (north, east) flying ``vel``: the trajectory
        starts from its state."""
        self.traj[0], self.traj[1], self.traj[2] = here, vel, 0.0
        self.leg_from = np.array(here, dtype=float)
        self._speed_held = float(np.hypot(*vel))

    @property
    def state(self) -> int:
        """MISSION_CURRENT's mission_state."""
        if not self.steps:
            return mav.MISSION_STATE_NO_MISSION
        return mav.MISSION_STATE_COMPLETE if self.complete else mav.MISSION_STATE_ACTIVE

    def velocity(self, here: np.ndarray, alt: float, params: dict[str, float], dt: float) -> np.ndarray | None:
        """The NED velocity target from ``here`` (north, east) at ``alt``, one step of ``dt`` on: the
        trajectory's velocity and the position loop's pull onto it; the items done on the way are passed.
        None: nothing left to fly (the caller holds)."""
        while self.seq < len(self.steps) and self.steps[self.seq].command != mav.MAV_CMD_NAV_WAYPOINT:
            st = self.steps[self.seq]
            if st.command == mav.MAV_CMD_DO_CHANGE_SPEED and st.params[1] > 0:
                self.speed = st.params[1]
            self.reached.append(self.seq)
            self.seq += 1
        if self.seq >= len(self.steps):
            self.complete = bool(self.steps)
            return None
        wp = self.steps[self.seq]
        accept = wp.params[1] if wp.params[1] > 0 else params["NAV_ACC_RAD"]
        if float(np.hypot(*(wp.ne - here))) <= accept and abs(alt - wp.alt) <= params["NAV_MC_ALT_RAD"]:
            self.reached.append(self.seq)
            self.seq += 1
            self.leg_from = wp.ne.copy()
            return self.velocity(here, alt, params, dt)
        self._advance(wp.ne, self._next(self.seq), accept, here, params, dt)
        v = np.zeros(3)
        v[:2] = self.traj[1] + params["MPC_XY_P"] * (self.traj[0] - here)
        v[2] = -(wp.alt - alt)              # NED down: a 1/s loop on the altitude
        return v

    def _advance(self, target: np.ndarray, nxt: np.ndarray | None, accept: float, here: np.ndarray,
                 params: dict[str, float], dt: float) -> None:
        """One step of PX4's trajectory towards ``target`` (then ``nxt``, if any)."""
        pos, vel, acc = self.traj
        jerk, acc_max = params["MPC_JERK_AUTO"], params["MPC_ACC_HOR"]
        cruise = self.speed or params["MPC_XY_CRUISE"]
        to_target = target - pos
        dist = float(np.hypot(*to_target))
        at_target = 0.0
        next_leg = 0.0 if nxt is None else float(np.hypot(*(nxt - target)))
        if nxt is not None and next_leg > accept:
            alpha = _angle(to_target, target - nxt)
            turn = math.sqrt(params["MPC_XY_TRAJ_P"] * acc_max * accept * math.tan(min(alpha, math.pi - 1e-6) / 2))
            at_target = min(turn, speed_to_stop(jerk, acc_max, next_leg, 0.0), cruise)
        limit = min(cruise, speed_to_stop(jerk, acc_max, dist, at_target))
        speed = float(np.hypot(*vel))
        turning = speed > 0.2 and dist > accept and float(vel @ to_target) < 0.98 * speed * dist
        aim = target
        if turning:
            limit = min(self._speed_held, limit)
            aim = self._l1_point(target, accept)
        else:
            self._speed_held = limit
        d = aim - pos
        nd = float(np.hypot(*d))
        wanted = d / nd * limit if nd > 1e-9 else np.zeros(2)
        lag = pos - here
        stretch = 1.0
        if float(lag @ vel) >= 0.0:
            stretch = 1.0 - min(1.0, float(np.hypot(*lag)) / params["MPC_XY_ERR_MAX"])
        step = dt * stretch
        dv = wanted - vel
        ndv = float(np.hypot(*dv))
        # the acceleration that reaches the wanted velocity without overshoot under the jerk limit
        goal = dv / ndv * min(acc_max, math.sqrt(2.0 * jerk * ndv)) if ndv > 1e-9 else np.zeros(2)
        da = goal - acc
        nda = float(np.hypot(*da))
        if nda > jerk * step:
            da *= jerk * step / nda
        acc += da
        vel += acc * step
        pos += vel * step

    def _l1_point(self, target: np.ndarray, accept: float) -> np.ndarray:
        """Where the trajectory aims while turning onto the leg to ``target``: the point L1_M from it on the
        leg (PX4's L1-style crossing point), or the target once past it."""
        pos = self.traj[0]
        leg = target - self.leg_from
        length = float(np.hypot(*leg))
        if length < 1e-9:
            return target
        u = leg / length
        along = float((pos - self.leg_from) @ u)
        if along >= length:
            return target
        closest = self.leg_from + u * along
        cross = float(np.hypot(*(closest - pos)))
        l1 = max(accept, L1_M)
        return closest + u * (math.sqrt(l1 * l1 - cross * cross) if l1 > cross else 0.0)

    def last_waypoint(self) -> Step | None:
        return next((s for s in reversed(self.steps) if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)

    def _next(self, seq: int) -> np.ndarray | None:
        nxt = next((s for s in self.steps[seq + 1:] if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)
        return None if nxt is None else nxt.ne


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two vectors (pi where either is zero)."""
    na, nb = float(np.hypot(*a)), float(np.hypot(*b))
    if na < 1e-9 or nb < 1e-9:
        return math.pi
    return math.acos(max(-1.0, min(1.0, float(a @ b) / (na * nb))))
