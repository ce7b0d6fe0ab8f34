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

from dataclasses import dataclass

import numpy as np

from .grid import Grid

_ALL_PAIRS = 8   # up to this many drones, compare every pair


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
        self._lower: dict[int, np.ndarray] = {}    # [i, j]: j < i (a lower index wins a tie), per fleet size

    @property
    def size(self) -> int:
        return len(self.ox)

    def _cells(self, p: np.ndarray):
        """The stencil's cells around each position: flat indices, on-grid mask, p - X_k and its square."""
        g = self.grid
        cx = np.floor((p[:, 0] - g.x0) / g.cx).astype(np.int64)
        cy = np.floor((p[:, 1] - g.y0) / g.cy).astype(np.int64)
        ix = cx[:, None] + self.ox[None, :]
        iy = cy[:, None] + self.oy[None, :]
        valid = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
        # p_i - X_k = (p_i - centre of the drone's cell) - offset
        dx = (p[:, 0] - g.x0 - (cx + 0.5) * g.cx)[:, None] - self._oxm[None, :]
        dy = (p[:, 1] - g.y0 - (cy + 0.5) * g.cy)[:, None] - self._oym[None, :]
        return np.where(valid, ix * g.ny + iy, 0), valid, dx, dy, dx * dx + dy * dy

    def view(self, positions: np.ndarray) -> LocalView:
        p = np.asarray(positions, dtype=float)
        idx, valid, dx, dy, d2 = self._cells(p)
        own = valid & (d2 <= self.radius ** 2)
        near = valid & (d2 < (2 * self.sigma) ** 2)
        if len(p) > 1:
            own &= self._nearest(p, dx, dy, d2)
        l = np.where(own, np.exp(d2 * self._neg_inv_2s2), 0.0)
        return LocalView(idx=idx, own=own, l=l, dx=dx, dy=dy, near=near)

    def footprint(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell indices and sensing values (M, S) around each of M positions, with no Voronoi split:
        a batch of positions along a planned path, not one fleet (cells off the grid have l = 0)."""
        idx, valid, _dx, _dy, d2 = self._cells(np.asarray(positions, dtype=float).reshape(-1, 2))
        return idx, np.where(valid & (d2 <= self.radius ** 2), np.exp(d2 * self._neg_inv_2s2), 0.0)

    def _nearest(self, p, dx, dy, d2) -> np.ndarray:
        """Mask of stencil cells whose nearest drone is their own (ties to the lower index).

        Only drones within 2R plus a cell diagonal can be nearer to a cell within R of p_i;
        with few drones all pairs are compared, with many only those competitors.
        """
        n = len(p)
        diff = p[None, :, :] - p[:, None, :]                         # p_j - p_i
        dist = np.hypot(diff[..., 0], diff[..., 1])
        reach = 2 * self.radius + 2 * np.hypot(self.grid.cx, self.grid.cy)
        comp = dist < reach
        np.fill_diagonal(comp, False)
        if n <= _ALL_PAIRS:
            has, rel = comp, diff                                    # every j, in index order
            lower = self._lower.get(n)
            if lower is None:
                lower = self._lower[n] = np.arange(n)[None, :] < np.arange(n)[:, None]
        else:
            m = int(comp.sum(axis=1).max())
            if m == 0:
                return np.ones(d2.shape, dtype=bool)
            order = np.argsort(~comp, axis=1, kind="stable")[:, :m]  # competitors first
            rows = np.arange(n)[:, None]
            has = comp[rows, order]
            rel = diff[rows, order]                                  # (N, m, 2)
            lower = order < rows                                     # a lower index wins ties
        # p_j - X_k = (p_j - p_i) + (p_i - X_k)
        e2 = (rel[:, :, 0, None] + dx[:, None, :]) ** 2 + (rel[:, :, 1, None] + dy[:, None, :]) ** 2
        beaten = (e2 < d2[:, None, :]) | ((e2 == d2[:, None, :]) & lower[:, :, None])
        return ~np.any(beaten & has[:, :, None], axis=1)
