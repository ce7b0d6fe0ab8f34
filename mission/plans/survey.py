"""The survey a user would fly instead: boustrophedon lanes over the field, at the speed limit.

The field (the area with priority, not the padded flight box) is split across
x into N strips, one per drone; each drone flies lanes along y (along the
rows) spaced ``spacing`` apart in its strip, each lane only as long as the
field is under it, turning at the ends. ``crosshatch`` adds the second pass
of the usual 3-D mapping pattern: the field split across y into N strips, lanes
along x. A survey is flown as a lane plan (mission/plans/planner.py): the coverage
controller follows it through its safety filter and the drones hold at its end.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from mission.coverage.grid import Box, Grid
from mission.errors import InputError

Pattern = Literal["lanes", "crosshatch"]
Area = Literal["field", "importance"]


@dataclass(frozen=True)
class LanePlan:
    """Every drone's lanes, and what comes once they are flown: AACC goes on, or the drones hold (a plain
    survey). Planning chooses one; the controller flies it."""

    pattern: Pattern
    spacing: float
    paths: list[np.ndarray]
    then: Literal["aacc", "hold"] = "aacc"
    edges: bool = False              # lanes from edge to edge of the area (one more), not centred in the strips
    area: Area = "field"             # over the field, or over where psi0 holds importance (past the field)

    @property
    def label(self) -> str:
        return (f"{self.pattern} {self.spacing:.3g} m" + (" edge to edge" if self.edges else "")
                + (" over the importance" if self.area == "importance" else ""))


class Footprint:
    """Where the field has importance: a boolean mask on a ground grid, queried per lane."""

    def __init__(self, grid: Grid, valid: np.ndarray):
        self.grid = grid
        self.valid = np.asarray(valid, bool).reshape(grid.shape)

    def extent(self, along: str, c: float, half: float) -> tuple[float, float] | None:
        """The span along the lane (y for lanes along y) of valid cells within ``half`` of the lane at c."""
        g = self.grid
        xs = g.x0 + (np.arange(g.nx) + 0.5) * g.cx
        ys = g.y0 + (np.arange(g.ny) + 0.5) * g.cy
        if along == "y":
            cols = np.abs(xs - c) <= half
            hit = self.valid[cols].any(axis=0) if cols.any() else np.zeros(g.ny, bool)
            pos, cell = ys, g.cy
        else:
            rows = np.abs(ys - c) <= half
            hit = self.valid[:, rows].any(axis=1) if rows.any() else np.zeros(g.nx, bool)
            pos, cell = xs, g.cx
        if not hit.any():
            return None
        idx = np.flatnonzero(hit)
        return float(pos[idx[0]] - cell / 2), float(pos[idx[-1]] + cell / 2)

    def bounds(self) -> Box | None:
        """The box of the valid cells (None: there are none)."""
        cols, rows = np.flatnonzero(self.valid.any(axis=1)), np.flatnonzero(self.valid.any(axis=0))
        if not len(cols):
            return None
        g = self.grid
        return Box(g.x0 + cols[0] * g.cx, g.x0 + (cols[-1] + 1) * g.cx, g.y0 + rows[0] * g.cy,
                   g.y0 + (rows[-1] + 1) * g.cy)


def _lane_positions(a0: float, a1: float, n: int, spacing: float, edges: bool) -> tuple[list[np.ndarray], float]:
    """Each drone's lane positions across [a0, a1], and their spacing: k lanes centred in each of n equal
    strips (k the fewest at most ``spacing`` apart), or, ``edges``, the same spacing from edge to edge (n k + 1
    lanes, split as evenly as they go: the field's edges under a lane, not half a spacing in)."""
    k = max(1, int(np.ceil((a1 - a0) / n / spacing - 1e-9)))
    step = (a1 - a0) / (n * k)
    if edges:
        return np.array_split(a0 + np.arange(n * k + 1) * step, n), step
    return [a0 + (i * k + np.arange(k) + 0.5) * step for i in range(n)], step


def lanes(box: Box, n: int, spacing: float, along: str = "y", footprint: Footprint | None = None,
          edges: bool = False) -> list[np.ndarray]:
    """Waypoints (K, 2) of each drone's serpentine over its strip of ``box`` (lanes clipped to the footprint)."""
    if spacing <= 0:
        raise InputError(f"lane spacing {spacing}: must be > 0")
    a0, a1, b0, b1 = (box.x0, box.x1, box.y0, box.y1) if along == "y" else (box.y0, box.y1, box.x0, box.x1)
    out = []
    per_drone, step = _lane_positions(a0, a1, n, spacing, edges)
    for cs in per_drone:
        pts: list[tuple[float, float]] = []
        for c in cs:
            ends = (b0, b1) if footprint is None else footprint.extent(along, float(c), step / 2)
            if ends is None:
                continue                                         # nothing of the field under this lane
            if len(pts) // 2 % 2 == 1:
                ends = (ends[1], ends[0])
            pts += [(c, ends[0]), (c, ends[1])]
        w = np.array(pts) if pts else np.array([[float(np.mean(cs)) if len(cs) else (a0 + a1) / 2, b0]])
        out.append(w if along == "y" else w[:, ::-1])
    return out


def survey_paths(box: Box, n: int, spacing: float, pattern: Pattern = "lanes",
                 footprint: Footprint | None = None, edges: bool = False) -> list[np.ndarray]:
    paths = lanes(box, n, spacing, "y", footprint, edges)
    if pattern == "crosshatch":
        cross = lanes(box, n, spacing, "x", footprint, edges)
        paths = [np.vstack([a, b]) for a, b in zip(paths, cross)]
    return paths
