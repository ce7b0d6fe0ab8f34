"""A plain lawnmower survey, for comparison: boustrophedon lanes flown at the speed limit.

The flight box is split across x into N strips, one per drone; each drone flies
lanes along y (along the rows, the default) spaced ``spacing`` apart in its
strip, turning at the ends. It answers like the coverage controller
(``command(p, state, view) -> Command``), so the same simulator and run
directory serve both.
"""
from __future__ import annotations

import numpy as np

from .controller import Command, coverage_terms
from .errors import InputError
from .grid import Box
from .importance import ImportanceState
from .neighbourhood import LocalView


def lanes(box: Box, n: int, spacing: float, along: str = "y") -> list[np.ndarray]:
    """Waypoints (K, 2) of each drone's serpentine over its strip."""
    if spacing <= 0:
        raise InputError(f"lane spacing {spacing}: must be > 0")
    a0, a1, b0, b1 = (box.x0, box.x1, box.y0, box.y1) if along == "y" else (box.y0, box.y1, box.x0, box.x1)
    edges = np.linspace(a0, a1, n + 1)
    out = []
    for i in range(n):
        lo, hi = edges[i], edges[i + 1]
        k = max(1, int(np.ceil((hi - lo) / spacing - 1e-9)))
        cs = lo + (np.arange(k) + 0.5) * (hi - lo) / k            # lanes evenly spread in the strip
        pts = []
        for j, c in enumerate(cs):
            ends = (b0, b1) if j % 2 == 0 else (b1, b0)
            pts += [(c, ends[0]), (c, ends[1])]
        w = np.array(pts)
        out.append(w if along == "y" else w[:, ::-1])
    return out


class SurveyPlanner:
    def __init__(self, box: Box, n: int, u_max: float, spacing: float, sigma: float, delta: float,
                 along: str = "y", dt: float = 0.05):
        self.paths = lanes(box, n, spacing, along)
        self.next = np.zeros(n, dtype=int)
        self.u_max, self.sigma, self.delta, self.dt = u_max, sigma, delta, dt
        self.n = n

    def done(self) -> bool:
        return all(k >= len(p) for k, p in zip(self.next, self.paths))

    def command(self, positions: np.ndarray, state: ImportanceState, view: LocalView) -> Command:
        p = np.asarray(positions, float)
        u = np.zeros((self.n, 2))
        for i in range(self.n):
            path = self.paths[i]
            while self.next[i] < len(path):
                d = path[self.next[i]] - p[i]
                dist = float(np.hypot(*d))
                if dist > self.u_max * self.dt * 0.5:
                    u[i] = d / dist * min(self.u_max, dist / self.dt)
                    break
                self.next[i] += 1
        I, _, _ = coverage_terms(view, state.psi, self.sigma, self.delta)
        return Command(u=u, I=I, h=np.full(self.n, np.nan), slack=np.zeros(self.n), u_nom=u.copy(), solved=True)
