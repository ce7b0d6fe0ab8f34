"""Regular grids in the field frame (x across the rows, y along them, metres).

Arrays on a grid are indexed ``[ix, iy]`` (x first); flat indices are
``ix * ny + iy`` (C order of shape ``(nx, ny)``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class Box:
    """Axis-aligned rectangle ``[x0, x1] x [y0, y1]`` in the field frame."""

    x0: float
    x1: float
    y0: float
    y1: float

    def expanded(self, margin: float) -> Box:
        return Box(self.x0 - margin, self.x1 + margin, self.y0 - margin, self.y1 + margin)

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return ((p[..., 0] >= self.x0 - tol) & (p[..., 0] <= self.x1 + tol)
                & (p[..., 1] >= self.y0 - tol) & (p[..., 1] <= self.y1 + tol))

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


class Grid(NamedTuple):
    """Cells of size ``(cx, cy)`` tiling a box from its lower-left corner ``(x0, y0)``. A named tuple, so the
    compiled stencil kernel reads it as one argument (mission.coverage.neighbourhood)."""

    x0: float
    y0: float
    cx: float
    cy: float
    nx: int
    ny: int

    @classmethod
    def covering(cls, box: Box, cx: float, cy: float) -> Grid:
        """The smallest grid of (cx, cy) cells anchored at the box corner that covers it."""
        nx = int(np.ceil((box.x1 - box.x0) / cx - 1e-9))
        ny = int(np.ceil((box.y1 - box.y0) / cy - 1e-9))
        return cls(box.x0, box.y0, cx, cy, max(nx, 1), max(ny, 1))

    @classmethod
    def from_centres(cls, xc: tuple[float, float], yc: tuple[float, float],
                     nx: int, ny: int) -> Grid:
        """Grid whose first and last cell centres are ``xc`` and ``yc`` (inclusive)."""
        cx = (xc[1] - xc[0]) / (nx - 1) if nx > 1 else 1.0
        cy = (yc[1] - yc[0]) / (ny - 1) if ny > 1 else 1.0
        return cls(xc[0] - cx / 2, yc[0] - cy / 2, cx, cy, nx, ny)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nx, self.ny)

    @property
    def size(self) -> int:
        return self.nx * self.ny

    @property
    def cell_area(self) -> float:
        return self.cx * self.cy

    @property
    def box(self) -> Box:
        return Box(self.x0, self.x0 + self.nx * self.cx, self.y0, self.y0 + self.ny * self.cy)

    @property
    def xc(self) -> np.ndarray:
        return self.x0 + (np.arange(self.nx) + 0.5) * self.cx

    @property
    def yc(self) -> np.ndarray:
        return self.y0 + (np.arange(self.ny) + 0.5) * self.cy

    def centres(self) -> np.ndarray:
        """All cell centres, shape ``(size, 2)``, in flat-index order."""
        gx, gy = np.meshgrid(self.xc, self.yc, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices ``(ix, iy)`` of points and whether they fall inside the grid.

        This is the single definition of "the cell that contains a point": the
        compression and phi-on-demand both use it, so they always agree.
        """
        fx = np.floor((np.asarray(x) - self.x0) / self.cx)
        fy = np.floor((np.asarray(y) - self.y0) / self.cy)
        inside = (fx >= 0) & (fx < self.nx) & (fy >= 0) & (fy < self.ny)
        return fx.astype(np.int64), fy.astype(np.int64), inside
