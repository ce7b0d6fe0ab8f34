"""Waypoint following at the speed limit: how a lane plan (a survey, a chosen plan) is flown."""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

# A vehicle off its leg's line is steered back onto it at CROSS_GAIN times the distance, at most CROSS_SHARE
# of u_max, the rest of u_max along the leg. Heading for the leg's end alone pulls a drift back only as the
# end comes near (u_max / 40 m on a 40 m lane: 8 s), and PX4 SIH's position estimate wanders 1-2 m in 10 s
# on a lane (README, issue 26): the tracks bowed up to 2.9 m off their lanes and left stripes. 1/s against
# the velocity response's lag (about 0.8 s on SIH, part of it taken by the controller's look-ahead) is
# damped; flown exactly (single integrators) the drone stays on the line and this changes nothing.
CROSS_GAIN = 1.0      # 1/s
CROSS_SHARE = 0.5


@njit("void(f8[:, :, ::1], i8[::1], f8[:, ::1], i8[::1], f8[:, ::1], f8, f8, f8[:, ::1])", cache=True, nogil=True)
def steer(way: np.ndarray, lengths: np.ndarray, frm: np.ndarray, nxt: np.ndarray, q: np.ndarray, u_max: float,
          dt: float, u: np.ndarray) -> None:
    """The velocity ``u`` (N, 2) for drones at ``q`` flying the padded waypoints ``way`` (N, W, 2) with
    ``lengths`` of them each, the current leg from ``frm`` to way[nxt]; frm and nxt move on in place as
    waypoints are reached (within half a tick's step) or passed along their leg (a vehicle that lags
    overshoots a turn: it goes on, it does not turn back, and holds the plan's next line). A drone with
    no waypoint left is given 0. Compiled: the flight's follower and the planner's rollouts
    (mission.vehicle.response.fly_lanes) share it."""
    width = way.shape[1]
    reach = u_max * dt * 0.5
    for i in range(way.shape[0]):
        while True:
            live = nxt[i] < lengths[i]
            j = min(nxt[i], width - 1)
            dx, dy = way[i, j, 0] - q[i, 0], way[i, j, 1] - q[i, 1]
            lx, ly = way[i, j, 0] - frm[i, 0], way[i, j, 1] - frm[i, 1]
            near = math.hypot(dx, dy) <= reach
            if not (live and (near or dx * lx + dy * ly < 0)):
                break
            if near:      # the next leg runs from here, as the exact flight (``track``) flies it
                frm[i, 0], frm[i, 1] = q[i, 0], q[i, 1]
            else:         # overshot: the next leg's line is the plan's
                frm[i, 0], frm[i, 1] = way[i, j, 0], way[i, j, 1]
            nxt[i] += 1
        u[i, 0] = u[i, 1] = 0.0
        if not live:
            continue
        leg = math.hypot(lx, ly)
        if leg <= reach:                  # no line to hold (a leg from where the drone was): at the waypoint
            lx, ly, leg = dx, dy, max(math.hypot(dx, dy), 1e-300)
        tx, ty = lx / leg, ly / leg
        along = dx * tx + dy * ty          # >= 0: not passed
        cx, cy = dx - along * tx, dy - along * ty
        off = math.hypot(cx, cy)
        cross = min(CROSS_GAIN * off, CROSS_SHARE * u_max)
        if off > 0.0:
            u[i, 0], u[i, 1] = cx * cross / off, cy * cross / off
        speed = min(math.sqrt(u_max * u_max - cross * cross), along / dt)
        u[i, 0] += tx * speed
        u[i, 1] += ty * speed


class PathFollower:
    """Each drone flies its waypoints in turn at u_max: the kinematics every lane plan shares.

    ``command`` gives the velocity along the current leg, holding its line (``steer``), and moves on to
    the next waypoint once one is reached or passed. All drones are served at once (the paths are held
    padded in one array).
    """

    def __init__(self, paths: Sequence[np.ndarray], u_max: float, dt: float):
        self.paths = [np.asarray(w, float).reshape(-1, 2) for w in paths]
        self.lengths = np.array([len(w) for w in self.paths], dtype=np.int64)
        self.way = np.zeros((len(self.paths), max(1, int(self.lengths.max(initial=0))), 2))   # padded
        for i, w in enumerate(self.paths):
            self.way[i, :len(w)] = w
        self.next = np.zeros(len(self.paths), dtype=np.int64)
        self.u_max, self.dt = u_max, dt
        self._reach = u_max * dt * 0.5
        self._from: np.ndarray | None = None        # where each drone's current leg starts

    def done(self) -> bool:
        return bool(np.all(self.next >= self.lengths))

    def finish(self) -> None:
        """Every path flown: its drones' autopilots flew them (plan.execution = "mission")."""
        self.next[:] = self.lengths

    def command(self, positions: np.ndarray) -> np.ndarray:
        p = np.ascontiguousarray(positions, dtype=float)
        if self._from is None:
            self._from = p.copy()
        u = np.empty_like(p)
        steer(self.way, self.lengths, self._from, self.next, p, self.u_max, self.dt, u)
        return u

    def track(self, start: np.ndarray, n_ticks: int) -> tuple[np.ndarray, int]:
        """Positions (n_ticks, N, 2) at each tick of flying the paths from ``start`` with ``command`` and
        p += u dt (to rounding), computed a segment at a time; and the tick after which all are done."""
        step, h = self.u_max * self.dt, self._reach
        out = np.empty((n_ticks, len(self.paths), 2))
        last = 0
        for i, way in enumerate(self.paths):
            p = np.asarray(start[i], float)
            pts: list[np.ndarray] = []
            count = 0
            for w in way:
                if count >= n_ticks:
                    break
                d = w - p
                dist = float(np.hypot(*d))
                if dist <= h:
                    continue                      # reached at a tick's start: on to the next waypoint
                full = max(0, int(np.ceil(dist / step - 1.0 - 1e-12)))   # ticks with a full step
                k = np.arange(full)[:, None]
                pts.append(p + k * (d * (step / dist)))
                p_m = p + full * (d * (step / dist))
                count += full
                if dist - full * step > h:        # one more tick lands on the waypoint
                    pts.append(p_m[None, :])
                    count += 1
                    p = w.copy()
                else:
                    p = p_m
            last = max(last, count)
            seq = np.vstack([*pts, p[None, :]]) if pts else p[None, :]
            m = min(len(seq), n_ticks)
            out[:m, i] = seq[:m]
            out[m:, i] = seq[-1]
        return out, min(last, n_ticks)
