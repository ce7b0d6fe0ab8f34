"""Waypoint following at the speed limit: how a lane plan (a survey, a chosen plan) is flown."""
from __future__ import annotations

import numpy as np


class PathFollower:
    """Each drone flies its waypoints in turn at u_max: the kinematics every lane plan shares.

    ``command`` gives the velocity towards the current waypoint (slowing to land on it within a
    tick) and moves on to the next once it is reached or passed (a vehicle that lags its setpoints,
    or ticks slower than dt, overshoots a turn: it goes on, it does not turn back); a drone with no
    waypoint left is given 0. All drones are served at once (the paths are held padded in one array).
    """

    def __init__(self, paths: list[np.ndarray], u_max: float, dt: float):
        self.paths = [np.asarray(w, float).reshape(-1, 2) for w in paths]
        self.lengths = np.array([len(w) for w in self.paths], dtype=int)
        self.way = np.zeros((len(self.paths), max(1, int(self.lengths.max(initial=0))), 2))   # padded
        for i, w in enumerate(self.paths):
            self.way[i, :len(w)] = w
        self.next = np.zeros(len(self.paths), dtype=int)
        self.u_max, self.dt = u_max, dt
        self._reach = u_max * dt * 0.5
        self._from: np.ndarray | None = None        # where each drone's current leg starts

    def done(self) -> bool:
        return bool(np.all(self.next >= self.lengths))

    def command(self, positions: np.ndarray) -> np.ndarray:
        p = np.asarray(positions, float)
        rows = np.arange(len(self.paths))
        if self._from is None:
            self._from = p.copy()
        while True:
            live = self.next < self.lengths
            w = self.way[rows, np.minimum(self.next, self.way.shape[1] - 1)]
            d = w - p
            dist = np.hypot(d[:, 0], d[:, 1])
            leg = w - self._from
            passed = np.einsum("nd,nd->n", -d, leg) > 0           # beyond the waypoint along its leg
            reached = live & ((dist <= self._reach) | passed)
            if not reached.any():
                break
            self._from[reached] = w[reached]
            self.next[reached] += 1
        scale = np.where(live, np.minimum(self.u_max, dist / self.dt) / np.maximum(dist, 1e-300), 0.0)
        return d * scale[:, None]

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
