"""Importance state psi on the drone grid and its decay under observation.

Only psi is integrated (docs/model.md, Importance). The default step is exact for
positions held over dt: psi_k <- psi_k * exp(-delta * max_i l_ik * dt), which is
unconditionally stable; ``euler`` reproduces the reference code
(psi_k <- max(0, psi_k * (1 - delta * l_ik * dt))) for comparison only.
J is kept by subtracting what each step removes, so it never increases.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from mission.coverage.grid import Grid
from mission.coverage.neighbourhood import LocalView

SCHEMES = ("exact", "euler")


class ImportanceState:
    def __init__(self, grid: Grid, psi0: np.ndarray, delta: float, scheme: str = "exact"):
        if scheme not in SCHEMES:
            raise ValueError(f"psi update scheme {scheme!r}: allowed {SCHEMES}")
        psi0 = np.asarray(psi0, dtype=float).ravel()
        if psi0.size != grid.size:
            raise ValueError(f"psi0 has {psi0.size} cells, the grid {grid.size}")
        if not np.all(np.isfinite(psi0)) or np.any(psi0 < 0):
            raise ValueError("psi0 must be finite and non-negative")
        self.grid = grid
        self.delta = delta
        self.scheme = scheme
        self.psi0 = psi0.copy()
        self.psi = psi0.copy()
        self.J0 = float(psi0.sum())
        self.J = self.J0
        self.exposed: np.ndarray | None = None     # with track_exposure: the exponent each cell has decayed by

    def track_exposure(self, exposed: np.ndarray | None = None) -> np.ndarray:
        """Keep the exposure this state's own decay adds per cell (delta l dt, summed), from ``exposed`` or
        zero: with the exact scheme psi = psi0 exp(-exposure), so exposures from several bridges add in any
        order (mission.coverage.shared)."""
        if self.scheme != "exact":
            raise ValueError("shared coverage needs importance.update = \"exact\" (exposures add only then)")
        self.exposed = np.zeros(self.grid.size) if exposed is None else np.asarray(exposed, float).ravel().copy()
        if self.exposed.size != self.grid.size:
            raise ValueError(f"exposure has {self.exposed.size} cells, the grid {self.grid.size}")
        return self.exposed

    def decay(self, view: LocalView, dt: float) -> None:
        """Apply dt seconds of observation by drones at the positions ``view`` was made for."""
        if dt > 0:
            self.J -= _decay(self.psi, view.idx, view.own, view.l, self.delta * dt, self.scheme == "exact")
            if self.exposed is not None:
                np.add.at(self.exposed, view.idx[view.own], self.delta * dt * view.l[view.own])

    def expose(self, cells: np.ndarray, exposure: np.ndarray) -> None:
        """Exposure seen elsewhere (another bridge's drones): psi_k <- psi_k exp(-exposure_k); not this state's
        own, so not added to ``exposed``."""
        cells = np.asarray(cells, dtype=np.int64)
        if cells.size == 0:
            return
        old = self.psi[cells]
        new = old * np.exp(-np.asarray(exposure, float))
        self.psi[cells] = new
        self.J -= float((old - new).sum())

    def j_near(self, view: LocalView) -> np.ndarray:
        """Importance within 2 sigma of each drone (the paper's J_near is drone 1's)."""
        out = np.empty(len(view.idx))
        _j_near(self.psi, view.idx, view.near, out)
        return out

    def restore(self, psi: np.ndarray) -> None:
        """Continue from a saved psi (a resumed mission); J follows it."""
        psi = np.asarray(psi, dtype=float).ravel()
        if psi.size != self.grid.size or not np.all(np.isfinite(psi)) or np.any(psi < 0):
            raise ValueError(f"saved psi does not fit this mission's grid of {self.grid.size} cells")
        self.psi = np.minimum(psi, self.psi0)
        self.J = float(self.psi.sum())


@njit("f8(f8[::1], i8[:, ::1], b1[:, ::1], f8[:, ::1], f8, b1)", cache=True, nogil=True)
def _decay(psi: np.ndarray, idx: np.ndarray, own: np.ndarray, l: np.ndarray, delta_dt: float, exact: bool) -> float:
    """psi_k <- psi_k exp(-delta l dt) (or the Euler step) on each drone's own cells; what it removed."""
    removed = 0.0
    n, size = idx.shape
    for i in range(n):
        for s in range(size):
            if own[i, s]:
                k = idx[i, s]
                old = psi[k]
                new = old * math.exp(-delta_dt * l[i, s]) if exact else max(old * (1.0 - delta_dt * l[i, s]), 0.0)
                psi[k] = new
                removed += old - new
    return removed


@njit("void(f8[::1], i8[:, ::1], b1[:, ::1], f8[::1])", cache=True, nogil=True)
def _j_near(psi: np.ndarray, idx: np.ndarray, near: np.ndarray, out: np.ndarray) -> None:
    n, size = idx.shape
    for i in range(n):
        acc = 0.0
        for s in range(size):
            if near[i, s]:
                acc += psi[idx[i, s]]
        out[i] = acc
