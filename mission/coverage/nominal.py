"""Voronoi-centroid nominal input: u_nom_i = sat_{u_nom_max}(c_i - p_i).

c_i is the psi-weighted centroid of drone i's Voronoi cell over the *whole*
grid, so a drone in a depleted region is pulled towards importance far beyond
its sensing range (where g_i underflows to zero). The centroid is taken on a
coarse grid of block sums (at most ``max_cells`` blocks), which keeps the cost
per tick bounded on large fields.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from mission.coverage.grid import Grid

if TYPE_CHECKING:
    from mission.coverage.importance import ImportanceState


class CentroidNominal:
    def __init__(self, grid: Grid, cap: float, max_cells: int = 50_000):
        self.grid = grid
        self.cap = cap
        self.block = max(1, int(np.ceil(np.sqrt(grid.size / max_cells))))
        b = self.block
        self._nxc = -(-grid.nx // b)
        self._nyc = -(-grid.ny // b)
        self._pad = np.zeros((self._nxc * b, self._nyc * b))
        # block centres are mass-weighted at each tick; the fine centres are fixed
        gx, gy = np.meshgrid(grid.xc, grid.yc, indexing="ij")
        self._wx = np.zeros_like(self._pad)
        self._wy = np.zeros_like(self._pad)
        self._wx[:grid.nx, :grid.ny] = gx
        self._wy[:grid.nx, :grid.ny] = gy

    def centroids(self, positions: np.ndarray, psi: np.ndarray,
                  others: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Centroids (N, 2) and masses (N,) of the drones' Voronoi cells; ``others`` (other bridges' drones on
        the field) take their cells too: left out, each bridge's drones would be drawn to centroids of cells
        that reach over the other bridges' drones."""
        g, b = self.grid, self.block
        pad = self._pad
        pad[:g.nx, :g.ny] = psi.reshape(g.shape)
        shp = (self._nxc, b, self._nyc, b)
        mass = pad.reshape(shp).sum(axis=(1, 3)).ravel()
        mx = (pad * self._wx).reshape(shp).sum(axis=(1, 3)).ravel()
        my = (pad * self._wy).reshape(shp).sum(axis=(1, 3)).ravel()
        live = mass > 0
        n = len(positions)
        if not np.any(live):
            return np.asarray(positions, dtype=float).copy(), np.zeros(n)
        cxm = mx[live] / mass[live]
        cym = my[live] / mass[live]
        sites = np.asarray(positions, dtype=float) if others is None or not len(others) else \
            np.vstack([positions, np.asarray(others, dtype=float).reshape(-1, 2)])
        owner = cKDTree(sites).query(np.stack([cxm, cym], axis=1))[1]
        m = np.bincount(owner, weights=mass[live], minlength=len(sites))[:n]
        sx = np.bincount(owner, weights=mx[live], minlength=len(sites))[:n]
        sy = np.bincount(owner, weights=my[live], minlength=len(sites))[:n]
        c = np.asarray(positions, dtype=float).copy()
        has = m > 0
        c[has, 0] = sx[has] / m[has]
        c[has, 1] = sy[has] / m[has]
        return c, m

    def command(self, positions: np.ndarray, state: ImportanceState, others: np.ndarray | None = None) -> np.ndarray:
        c, _ = self.centroids(positions, state.psi, others)
        d = c - np.asarray(positions, dtype=float)
        norm = np.hypot(d[:, 0], d[:, 1])
        scale = np.where(norm > self.cap, self.cap / np.maximum(norm, 1e-12), 1.0)
        return d * scale[:, None]
