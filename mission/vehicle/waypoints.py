"""How PX4 flies a multicopter's mission waypoints, read from PX4's source (src/lib/motion_planning/
PositionSmoothing.cpp, TrajectoryConstraints.hpp): a jerk-limited trajectory (MPC_JERK_AUTO, MPC_ACC_HOR)
towards the waypoint at the speed from which it can still slow down to the speed its turn allows (a circle
through the acceptance radius at MPC_XY_TRAJ_P times MPC_ACC_HOR), steering on an L1 point 5 m ahead on the
leg while turning; the trajectory's clock slows as the vehicle falls behind it (by the lag over
MPC_XY_ERR_MAX), and the vehicle follows it with its position loop (MPC_XY_P) and the trajectory's velocity
fed forward.

The emulator's missions (sim.mission_flight) and the planner's prediction of a lane plan flown as missions
(``fly_missions``) both fly it. No I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mission.vehicle.response import TAU, horizontal_step

L1_M = 5.0            # PX4's look-ahead on the leg while turning (PositionSmoothing::_getL1Point)
ACCEPT_M = 1.0        # m: a lane waypoint's acceptance radius (its param 2); a lane's end is a turn, reached close
# m: that of the end of a hop between lanes (the next lane's start). PX4 SIH runs on past a lane's end and came
# to 1.05-1.1 m of the hop's end, then wandered 3-5 s before it was within 1 m (hops of 2.0-5.1 s, the orchard's
# 3.0-7.5 s); at 1.5 m its hops took 0.3-2.3 s, the lanes as long (40 m lanes at 5 m/s, 2.5 m apart, 2026-12-24)
HOP_ACCEPT_M = 1.5
HOP_M = L1_M          # m: a leg shorter than this, between two longer ones, is a hop
SETTLE_S = 1.5        # s after its last waypoint before a vehicle is taken into offboard (PX4 holds first)


def speed_to_stop(jerk: float, acc: float, dist: float, final: float) -> float:
    """The highest speed from which a jerk- and acceleration-limited trajectory slows to ``final`` within
    ``dist``, as PX4 bounds it (computeMaxSpeedFromDistance: a constant deceleration after 2 acc / jerk)."""
    b = 4.0 * acc * acc / jerk
    c = -2.0 * acc * dist - final * final
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final)


def angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two vectors (pi where either is zero)."""
    na, nb = float(np.hypot(*a)), float(np.hypot(*b))
    if na < 1e-9 or nb < 1e-9:
        return math.pi
    return math.acos(max(-1.0, min(1.0, float(a @ b) / (na * nb))))


@dataclass
class Trajectory:
    """The trajectory PX4 generates between waypoints and the vehicle follows: position, velocity,
    acceleration (north, east or x, y: any horizontal frame)."""

    state: np.ndarray = field(default_factory=lambda: np.zeros((3, 2)))
    leg_from: np.ndarray = field(default_factory=lambda: np.zeros(2))   # where the current leg starts
    _speed_held: float = 0.0              # the speed limit before a turn, kept through it (as PX4 does)

    def enter(self, here: np.ndarray, vel: np.ndarray) -> None:
        """The vehicle switches into the mission at ``here`` flying ``vel``: the trajectory starts from it."""
        self.state[0], self.state[1], self.state[2] = here, vel, 0.0
        self.leg_from = np.array(here, dtype=float)
        self._speed_held = float(np.hypot(*vel))

    def target(self, here: np.ndarray, params: dict[str, float]) -> np.ndarray:
        """The horizontal velocity the vehicle at ``here`` is asked for: the trajectory's, fed forward, and the
        position loop's pull onto it."""
        return self.state[1] + params["MPC_XY_P"] * (self.state[0] - here)

    def advance(self, target: np.ndarray, nxt: np.ndarray | None, accept: float, cruise: float,
                here: np.ndarray, params: dict[str, float], dt: float) -> None:
        """One step of ``dt`` towards ``target`` (then ``nxt``, if any) at most at ``cruise``."""
        pos, vel, acc = self.state
        jerk, acc_max = params["MPC_JERK_AUTO"], params["MPC_ACC_HOR"]
        to_target = target - pos
        dist = float(np.hypot(*to_target))
        at_target = 0.0
        next_leg = 0.0 if nxt is None else float(np.hypot(*(nxt - target)))
        if nxt is not None and next_leg > accept:
            alpha = angle(to_target, target - nxt)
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
        pos = self.state[0]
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


def acceptance(way: np.ndarray) -> np.ndarray:
    """Each waypoint's acceptance radius in a lane mission: HOP_ACCEPT_M where a hop ends and a lane starts,
    ACCEPT_M elsewhere."""
    way = np.asarray(way, dtype=float).reshape(-1, 2)
    radii = np.full(len(way), ACCEPT_M)
    if len(way) > 2:
        legs = np.hypot(*np.diff(way, axis=0).T)             # legs[k]: from waypoint k to k + 1
        radii[1:-1][(legs[:-1] < HOP_M) & (legs[1:] >= HOP_M)] = HOP_ACCEPT_M
    return radii


def fly_missions(paths: list[np.ndarray], start: np.ndarray, cruise: float, params: dict[str, float], dt: float,
                 n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Vehicles at ``start`` (N, 2), at altitude, each flying its path's waypoints as a mission at ``cruise``
    (its speed item) with the radii of ``acceptance``, as PX4 does (the trajectory above, the vehicle following
    it with PX4's velocity response, mission.vehicle.response): their positions (n_ticks, N, 2), a vehicle done
    holding where it braked, and the tick each reached its last waypoint (n_ticks if not)."""
    n = len(paths)
    p = np.asarray(start, dtype=float).copy()
    v, vint, target = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
    trajs = [Trajectory() for _ in range(n)]
    for tr, here in zip(trajs, p):
        tr.enter(here, np.zeros(2))
    radii = [acceptance(way) for way in paths]
    seq = np.zeros(n, dtype=np.int64)
    done = np.full(n, n_ticks, dtype=np.int64)
    track = np.empty((n_ticks, n, 2))
    for k in range(n_ticks):
        track[k] = p
        for i, (tr, way) in enumerate(zip(trajs, paths)):
            while seq[i] < len(way) and float(np.hypot(*(way[seq[i]] - p[i]))) <= radii[i][seq[i]]:
                tr.leg_from = way[seq[i]].copy()
                seq[i] += 1
            if seq[i] >= len(way):
                done[i] = min(done[i], k)
                target[i] = 0.0                   # Hold: PX4 brakes to a stop
                continue
            nxt = way[seq[i] + 1] if seq[i] + 1 < len(way) else None
            tr.advance(way[seq[i]], nxt, float(radii[i][seq[i]]), cruise, p[i], params, dt)
            target[i] = tr.target(p[i], params)
        if np.all(done < n_ticks):
            return track[:k + 1], done
        # PX4's velocity loop behind its trajectory (as the emulator flies it): the velocity-only shortfall and
        # integral, at the 0.35 s lag and MPC_ACC_HOR this model was fitted with (the trajectory feeds its
        # acceleration forward, so not the offboard velocity setpoints' TAU_VELOCITY)
        horizontal_step(v, vint, target, dt, params["MPC_ACC_HOR"], params["MPC_XY_VEL_MAX"], True, TAU)
        p += v * dt
    return track, done
