"""What each drone sees this tick: the grid cells near it, their sensing values and its Voronoi share.

Sensing l = exp(-d^2 / 2 sigma^2) is below ``cutoff`` beyond
R = sigma * sqrt(2 ln(1/cutoff)); cells farther than R from every drone are
left out, so a tick costs O(N * cells within R) whatever the grid size.
Inside R, a cell belongs to drone i's Voronoi cell when i is its nearest drone
(ties to the lower index); as every drone has the same sigma, the nearest drone
is the one with the largest l, so the sets are disjoint and together hold
every cell where max_i l >= cutoff.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .grid import Grid


@dataclass
class LocalView:
    idx: np.ndarray    # (N, S) flat cell indices (0 where not valid)
    own: np.ndarray    # (N, S) cell within R and in drone i's Voronoi cell
    l: np.ndarray      # (N, S) sensing value, 0 where not own
    dx: np.ndarray     # (N, S) p_i - X_k, x
    dy: np.ndarray     # (N, S) p_i - X_k, y
    near: np.ndarray   # (N, S) cell within 2 sigma of p_i (any owner): J_near


class Stencil:
    """Precomputed cell offsets around a drone, reused every tick."""

    def __init__(self, grid: Grid, sigma: float, cutoff: float = 1e-12):
        self.grid = grid
        self.sigma = sigma
        self.radius = sigma * np.sqrt(2 * np.log(1 / cutoff))
        wx = int(np.ceil(self.radius / grid.cx)) + 1
        wy = int(np.ceil(self.radius / grid.cy)) + 1
        ox, oy = np.meshgrid(np.arange(-wx, wx + 1), np.arange(-wy, wy + 1), indexing="ij")
        # keep offsets whose cell can hold a point within R of some point of the drone's cell
        gap = (np.maximum(np.abs(ox) - 1, 0) * grid.cx) ** 2 + (np.maximum(np.abs(oy) - 1, 0) * grid.cy) ** 2
        keep = gap <= self.radius ** 2
        self.ox = ox[keep]
        self.oy = oy[keep]
        self._oxm = self.ox * grid.cx
        self._oym = self.oy * grid.cy
        self._neg_inv_2s2 = -1.0 / (2 * sigma ** 2)
        self._reach = 2 * self.radius + 2 * np.hypot(grid.cx, grid.cy)   # farther drones cannot own our cells

    @property
    def size(self) -> int:
        return len(self.ox)

    def _cells(self, p: np.ndarray, split: bool) -> LocalView:
        g = self.grid
        n, size = len(p), self.size
        out = LocalView(idx=np.empty((n, size), np.int64), own=np.empty((n, size), np.bool_),
                        l=np.empty((n, size)), dx=np.empty((n, size)), dy=np.empty((n, size)),
                        near=np.empty((n, size), np.bool_))
        _stencil_cells(np.ascontiguousarray(p, float), g.x0, g.y0, g.cx, g.cy, g.nx, g.ny, self.ox, self.oy,
                       self._oxm, self._oym, self.radius ** 2, (2 * self.sigma) ** 2, self._neg_inv_2s2,
                       self._reach if split else -1.0, out.idx, out.own, out.l, out.dx, out.dy, out.near)
        return out

    def view(self, positions: np.ndarray) -> LocalView:
        return self._cells(np.asarray(positions, dtype=float).reshape(-1, 2), split=True)

    def footprint(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell indices and sensing values (M, S) around each of M positions, with no Voronoi split:
        a batch of positions along a planned path, not one fleet (cells off the grid have l = 0)."""
        v = self._cells(np.asarray(positions, dtype=float).reshape(-1, 2), split=False)
        return v.idx, v.l


@njit("void(f8[:, ::1], f8, f8, f8, f8, i8, i8, i8[::1], i8[::1], f8[::1], f8[::1], f8, f8, f8, f8, "
       "i8[:, ::1], b1[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], b1[:, ::1])", cache=True)
def _stencil_cells(p, x0, y0, cx, cy, nx, ny, ox, oy, oxm, oym, r2, near2, neg_inv_2s2, reach,
                   idx, own, l, dx, dy, near):
    """The stencil's cells around each position. A cell within R is the drone's own unless another drone
    is nearer to it (ties to the lower index); only drones within ``reach`` (2R plus a cell diagonal) can
    be, and reach < 0 splits nothing (a footprint)."""
    n, size = idx.shape
    comp = np.empty(n, np.int64)
    for i in range(n):
        kx = math.floor((p[i, 0] - x0) / cx)
        ky = math.floor((p[i, 1] - y0) / cy)
        # p_i - X_k = (p_i - centre of the drone's cell) - offset
        bx = p[i, 0] - x0 - (kx + 0.5) * cx
        by = p[i, 1] - y0 - (ky + 0.5) * cy
        m = 0
        for j in range(n):
            if j != i and math.hypot(p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]) < reach:
                comp[m] = j
                m += 1
        for s in range(size):
            ix, iy = kx + ox[s], ky + oy[s]
            valid = 0 <= ix < nx and 0 <= iy < ny
            ddx, ddy = bx - oxm[s], by - oym[s]
            d2 = ddx * ddx + ddy * ddy
            dx[i, s], dy[i, s] = ddx, ddy
            idx[i, s] = ix * ny + iy if valid else 0
            near[i, s] = valid and d2 < near2
            mine = valid and d2 <= r2
            for q in range(m if mine else 0):
                j = comp[q]
                # p_j - X_k = (p_j - p_i) + (p_i - X_k)
                ex, ey = p[j, 0] - p[i, 0] + ddx, p[j, 1] - p[i, 1] + ddy
                e2 = ex * ex + ey * ey
                if e2 < d2 or (e2 == d2 and j < i):
                    mine = False
                    break
            own[i, s] = mine
            l[i, s] = math.exp(d2 * neg_inv_2s2) if mine else 0.0
