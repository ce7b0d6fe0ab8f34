"""The 5-D virtual field q = [x, y, z, theta_h, theta_v] and its compression onto the drone grid.

Angle convention (docs/model.md, Angles): ``theta_v`` in (0, pi/2] is the elevation
of the viewing ray at the target (pi/2 = straight above); ``theta_h`` is the
azimuth of the *drone as seen from the target*, counter-clockwise from +x.
So a target seen from its east (theta_h = 0) maps east of itself:

    zeta(q) = [x + (z_c - z) cot(theta_v) cos(theta_h),
               y + (z_c - z) cot(theta_v) sin(theta_h)]

The paper prints the same map with minus signs (theta_h measured from the
drone to the target); both describe the same geometry with theta_h shifted
by pi.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mission.coverage.grid import Grid


@dataclass(frozen=True)
class AngleBins:
    """Viewing-angle bins: azimuth over [-pi, pi), elevation bins stacked below ``elevation_top``."""

    n_azimuth: int = 60
    n_elevation: int = 5
    elevation_step: float = np.pi / 30
    elevation_top: float = np.pi / 2

    def __post_init__(self) -> None:
        if self.elevation_top - self.n_elevation * self.elevation_step <= 0:
            raise ValueError("elevation bins must stay above the horizon (theta_v > 0)")

    @property
    def azimuth_step(self) -> float:
        return 2 * np.pi / self.n_azimuth

    @property
    def azimuth(self) -> np.ndarray:
        """Bin centres of theta_h."""
        return -np.pi + (np.arange(self.n_azimuth) + 0.5) * self.azimuth_step

    @property
    def elevation(self) -> np.ndarray:
        """Bin centres of theta_v, highest first."""
        return self.elevation_top - (np.arange(self.n_elevation) + 0.5) * self.elevation_step

    @property
    def volume(self) -> float:
        return self.azimuth_step * self.elevation_step

    @property
    def count(self) -> int:
        return self.n_azimuth * self.n_elevation


def zeta(x: np.ndarray | float, y: np.ndarray | float, z: np.ndarray | float, theta_h: np.ndarray | float,
         theta_v: np.ndarray | float, z_c: float) -> tuple[np.ndarray, np.ndarray]:
    """Drone-plane position from which target (x, y, z) is seen at angles (theta_h, theta_v)."""
    r = (z_c - np.asarray(z, dtype=float)) / np.tan(theta_v)
    return x + r * np.cos(theta_h), y + r * np.sin(theta_h)


def _run_sums(a: np.ndarray, index: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Sums of ``a`` along ``axis`` over the runs of equal values of the non-decreasing ``index``, and the
    values; ground cells no larger than the drone cells make runs, equal ones make none to sum."""
    starts = np.flatnonzero(np.r_[True, index[1:] != index[:-1]])
    if len(starts) == len(index):
        return a, index
    return np.add.reduceat(a, starts, axis=axis), index[starts]


def _consecutive(u: np.ndarray) -> bool:
    return bool(u[-1] - u[0] + 1 == len(u))


@dataclass
class Compression:
    psi0: np.ndarray  # flat over the drone grid
    total: float      # A_phi * sum of phi(0) over the whole virtual field
    dropped: float    # the part whose zeta falls outside the drone grid

    @property
    def dropped_fraction(self) -> float:
        return self.dropped / self.total if self.total > 0 else 0.0


@dataclass
class VirtualField:
    """phi(0) on ground cells, uniform over the viewing angles (docs/model.md, Presets).

    ``phi0[ix, iy]`` is the importance of every (theta_h, theta_v) cell above
    ground cell (ix, iy); ``target_z`` is the target height (scalar or per cell).
    """

    ground: Grid
    phi0: np.ndarray
    bins: AngleBins
    z_c: float
    target_z: float | np.ndarray = 0.0

    def __post_init__(self) -> None:
        if self.phi0.shape != self.ground.shape:
            raise ValueError(f"phi0 has shape {self.phi0.shape}, the ground grid {self.ground.shape}")
        if np.any(np.asarray(self.target_z) >= self.z_c):
            raise ValueError("targets must lie below the flight altitude z_c")

    @property
    def cell_volume(self) -> float:
        """A_phi: ground cell area times angle-bin volume."""
        return self.ground.cell_area * self.bins.volume

    @property
    def size(self) -> int:
        return self.ground.size * self.bins.count

    @property
    def reach(self) -> float:
        """Largest horizontal distance between a target and the point it is seen from."""
        zmin = float(np.min(self.target_z))
        return (self.z_c - zmin) / np.tan(self.bins.elevation.min())

    def _ground_z(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.target_z, dtype=float), self.ground.shape).ravel()

    def compress(self, grid: Grid, chunk: int = 2_000_000) -> Compression:
        """psi_k(0) = A_phi * sum of phi_q(0) over q with zeta(q) in cell k: one scatter-add.

        With one target height every ground cell is seen at a given angle from the same offset, so a bin
        moves the whole ground grid by one shift (_compress_shifted). Otherwise the virtual field is visited
        in chunks of whole angle bins (a loop over a few hundred bins, never over cells) to bound the peak
        memory.
        """
        if np.ndim(self.target_z) == 0:
            return self._compress_shifted(grid)
        g = self.ground
        xg, yg = np.meshgrid(g.xc, g.yc, indexing="ij")
        xg, yg = xg.ravel(), yg.ravel()
        zg = self._ground_z()
        w = (self.cell_volume * self.phi0).ravel()
        nz = w > 0
        xg, yg, zg, w = xg[nz], yg[nz], zg[nz], w[nz]
        th, tv = np.meshgrid(self.bins.azimuth, self.bins.elevation, indexing="ij")
        th, tv = th.ravel(), tv.ravel()
        per = max(1, chunk // max(len(w), 1))
        psi0 = np.zeros(grid.size)
        for s in range(0, len(th), per):
            zx, zy = zeta(xg[:, None], yg[:, None], zg[:, None], th[None, s:s + per], tv[None, s:s + per], self.z_c)
            ix, iy, inside = grid.cell_of(zx, zy)
            ww = np.broadcast_to(w[:, None], zx.shape)
            flat = ix[inside] * grid.ny + iy[inside]
            psi0 += np.bincount(flat, weights=ww[inside], minlength=grid.size)
        kept = float(psi0.sum())
        total = float(w.sum()) * self.bins.count
        return Compression(psi0=psi0, total=total, dropped=max(total - kept, 0.0))

    def _compress_shifted(self, grid: Grid) -> Compression:
        """compress() for one target height: per angle bin the ground grid shifts by one offset, so the
        drone cell of ground cell (i, j) is (ix[i], iy[j]), both non-decreasing; each bin is then two
        run-sums (np.add.reduceat) over the ground cells inside the drone grid, added to one block of psi0.
        The cells are those of zeta() and Grid.cell_of, computed with the same arithmetic."""
        g = self.ground
        w = self.cell_volume * self.phi0
        th, tv = np.meshgrid(self.bins.azimuth, self.bins.elevation, indexing="ij")
        th, tv = th.ravel(), tv.ravel()
        r = (self.z_c - np.asarray(self.target_z, dtype=float)) / np.tan(tv)
        cos, sin = np.cos(th), np.sin(th)
        psi0 = np.zeros(grid.shape)
        for k in range(len(th)):
            ix = np.floor((g.xc + r[k] * cos[k] - grid.x0) / grid.cx)
            iy = np.floor((g.yc + r[k] * sin[k] - grid.y0) / grid.cy)
            cols = np.flatnonzero((ix >= 0) & (ix < grid.nx))
            rows = np.flatnonzero((iy >= 0) & (iy < grid.ny))
            if not len(cols) or not len(rows):
                continue
            ix = ix[cols[0]:cols[-1] + 1].astype(np.int64)
            iy = iy[rows[0]:rows[-1] + 1].astype(np.int64)
            block = w[cols[0]:cols[-1] + 1, rows[0]:rows[-1] + 1]
            block, ux = _run_sums(block, ix, 0)
            block, uy = _run_sums(block, iy, 1)
            if _consecutive(ux) and _consecutive(uy):       # a view: no fancy indexing
                psi0[ux[0]:ux[-1] + 1, uy[0]:uy[-1] + 1] += block
            else:
                psi0[np.ix_(ux, uy)] += block
        kept = float(psi0.sum())
        total = float(w.sum()) * self.bins.count
        return Compression(psi0=psi0.ravel(), total=total, dropped=max(total - kept, 0.0))

    def phi(self, points: np.ndarray, grid: Grid, psi0: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """phi over (theta_h, theta_v) at target points, shape (P, n_azimuth, n_elevation).

        Every virtual cell assigned to drone cell k decays by the same factor,
        so phi_q(t) = phi_q(0) * psi_k(t) / psi_k(0) with k = cell(zeta(q)).
        Viewpoints outside the drone grid are never observed and keep phi_q(0).
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        g = self.ground
        gx, gy, ok = g.cell_of(points[:, 0], points[:, 1])
        if not np.all(ok):
            raise ValueError(f"points {points[~ok].tolist()} lie outside the target field")
        x, y = g.xc[gx], g.yc[gy]
        z = self._ground_z().reshape(g.shape)[gx, gy]
        p0 = self.phi0[gx, gy]
        th, tv = np.meshgrid(self.bins.azimuth, self.bins.elevation, indexing="ij")
        zx, zy = zeta(x[:, None, None], y[:, None, None], z[:, None, None], th[None], tv[None], self.z_c)
        ix, iy, inside = grid.cell_of(zx, zy)
        flat = np.where(inside, ix * grid.ny + iy, 0)
        ratio = np.ones(zx.shape)
        den = psi0[flat]
        good = inside & (den > 0)
        ratio[good] = psi[flat[good]] / den[good]
        return p0[:, None, None] * ratio
