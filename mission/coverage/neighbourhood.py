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
from typing import NamedTuple

import numba
import numpy as np
from numba import njit

from mission.coverage.grid import Grid


class LocalView(NamedTuple):
    """Each drone's stencil cells this tick (the compiled kernels read it as one argument)."""

    idx: np.ndarray    # (N, S) flat cell indices (0 where not valid)
    own: np.ndarray    # (N, S) cell within R and in drone i's Voronoi cell
    l: np.ndarray      # (N, S) sensing value, 0 where not own
    dx: np.ndarray     # (N, S) p_i - X_k, x
    dy: np.ndarray     # (N, S) p_i - X_k, y
    near: np.ndarray   # (N, S) cell within 2 sigma of p_i (any owner): J_near


class Offsets(NamedTuple):
    """The stencil around a drone's cell: offsets in cells and in metres, the squared radii of R and of 2
    sigma, and -1 / (2 sigma^2)."""

    ox: np.ndarray
    oy: np.ndarray
    oxm: np.ndarray
    oym: np.ndarray
    r2: float
    near2: float
    neg_inv_2s2: float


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
        self.ox = ox[keep].astype(np.int64)
        self.oy = oy[keep].astype(np.int64)
        self._offsets = Offsets(self.ox, self.oy, self.ox * float(grid.cx), self.oy * float(grid.cy),
                                float(self.radius ** 2), float((2 * sigma) ** 2), -1.0 / (2 * float(sigma) ** 2))
        self._grid = Grid(float(grid.x0), float(grid.y0), float(grid.cx), float(grid.cy), int(grid.nx),
                          int(grid.ny))       # the types the kernel was compiled for
        self._reach = 2 * self.radius + 2 * np.hypot(grid.cx, grid.cy)   # farther drones cannot own our cells

    @property
    def size(self) -> int:
        return len(self.ox)

    def _cells(self, p: np.ndarray, split: bool) -> LocalView:
        n, size = len(p), self.size
        out = LocalView(idx=np.empty((n, size), np.int64), own=np.empty((n, size), np.bool_),
                        l=np.empty((n, size)), dx=np.empty((n, size)), dy=np.empty((n, size)),
                        near=np.empty((n, size), np.bool_))
        _stencil_cells(np.ascontiguousarray(p, float), self._grid, self._offsets, self._reach if split else -1.0,
                       out)
        return out

    def view(self, positions: np.ndarray) -> LocalView:
        return self._cells(np.asarray(positions, dtype=float).reshape(-1, 2), split=True)

    def footprint(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell indices and sensing values (M, S) around each of M positions, with no Voronoi split:
        a batch of positions along a planned path, not one fleet (cells off the grid have l = 0)."""
        v = self._cells(np.asarray(positions, dtype=float).reshape(-1, 2), split=False)
        return v.idx, v.l


_F1, _F2, _I1 = np.zeros(1), np.zeros((1, 1)), np.zeros(1, np.int64)
_I2, _B2 = np.zeros((1, 1), np.int64), np.zeros((1, 1), np.bool_)
_STENCIL_CELLS = numba.types.void(*(numba.typeof(e) for e in (
    np.zeros((1, 2)), Grid(0.0, 0.0, 1.0, 1.0, 1, 1), Offsets(_I1, _I1, _F1, _F1, 0.0, 0.0, 0.0), 0.0,
    LocalView(_I2, _B2, _F2, _F2, _F2, _B2))))


@njit(_STENCIL_CELLS, cache=True, nogil=True)
def _stencil_cells(p: np.ndarray, grid: Grid, offsets: Offsets, reach: float, out: LocalView) -> None:
    """The stencil's cells around each position, into ``out``. A cell within R is the drone's own unless
    another drone is nearer to it (ties to the lower index); only drones within ``reach`` (2R plus a cell
    diagonal) can be, and reach < 0 splits nothing (a footprint)."""
    n, size = out.idx.shape
    comp = np.empty(n, np.int64)
    for i in range(n):
        kx = math.floor((p[i, 0] - grid.x0) / grid.cx)
        ky = math.floor((p[i, 1] - grid.y0) / grid.cy)
        # p_i - X_k = (p_i - centre of the drone's cell) - offset
        bx = p[i, 0] - grid.x0 - (kx + 0.5) * grid.cx
        by = p[i, 1] - grid.y0 - (ky + 0.5) * grid.cy
        m = 0
        for j in range(n):
            if j != i and math.hypot(p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]) < reach:
                comp[m] = j
                m += 1
        for s in range(size):
            ix, iy = kx + offsets.ox[s], ky + offsets.oy[s]
            valid = 0 <= ix < grid.nx and 0 <= iy < grid.ny
            ddx, ddy = bx - offsets.oxm[s], by - offsets.oym[s]
            d2 = ddx * ddx + ddy * ddy
            out.dx[i, s], out.dy[i, s] = ddx, ddy
            out.idx[i, s] = ix * grid.ny + iy if valid else 0
            out.near[i, s] = valid and d2 < offsets.near2
            mine = valid and d2 <= offsets.r2
            for q in range(m if mine else 0):
                j = comp[q]
                # p_j - X_k = (p_j - p_i) + (p_i - X_k)
                ex, ey = p[j, 0] - p[i, 0] + ddx, p[j, 1] - p[i, 1] + ddy
                e2 = ex * ex + ey * ey
                if e2 < d2 or (e2 == d2 and j < i):
                    mine = False
                    break
            out.own[i, s] = mine
            out.l[i, s] = math.exp(d2 * offsets.neg_inv_2s2) if mine else 0.0
