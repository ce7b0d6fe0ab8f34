"""Resolve a mission's initial importance (synthetic orchard, priority raster or ready psi0) into a Scenario."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mission.config import Mission, MissionError
from mission.coverage.grid import Grid
from mission.maps.orchard import synthetic_priority
from mission.maps.priority import PriorityMap, load_priority
from mission.scenario import Scenario, build


def load_psi0(m: Mission) -> tuple[Grid, np.ndarray]:
    cfg = m.importance.psi0
    if cfg is None:
        raise MissionError("importance.source = 'psi0' needs an [importance.psi0] table")
    path = Path(cfg.path)
    if not path.exists():
        raise MissionError(f"importance.psi0.path = {cfg.path!r}: file not found")
    arr = np.load(path)
    if arr.ndim != 2:
        raise MissionError(f"importance.psi0.path = {cfg.path!r}: expected a 2-D array [ix, iy], got {arr.shape}")
    grid = Grid.from_centres(cfg.x, cfg.y, arr.shape[0], arr.shape[1])
    for axis, got, want in (("x", grid.cx, cfg.cell[0]), ("y", grid.cy, cfg.cell[1])):
        if abs(got - want) > 1e-6 * want:
            raise MissionError(f"importance.psi0: {axis} centres {getattr(cfg, axis)} over {arr.shape} cells "
                               f"give a {got:.6g} m cell, but cell = {want:g}")
    return grid, arr.astype(float)


def scenario_for(m: Mission, priority: str | Path | None = None) -> Scenario:
    """Build the scenario; ``priority`` (a raster path) overrides the mission's importance source."""
    imp = m.importance
    path = priority if priority is not None else (imp.raster if imp.source == "raster" else None)
    if path is not None:
        pm = load_priority(path, imp.raster_cell)
        if pm.origin is not None:   # the raster carries its field frame: fly in that one
            m = m.model_copy(update={"field": m.field.model_copy(update={
                "origin": (pm.origin[0], pm.origin[1], m.field.origin[2]), "heading_deg": pm.heading_deg})})
        return build(m, priority=pm)
    if imp.source == "psi0":
        return build(m, psi0=load_psi0(m))
    return build(m, priority=synthetic_map(m))


def synthetic_map(m: Mission) -> PriorityMap:
    """The synthetic orchard's priority map over the mission's field (importance.source = "synthetic")."""
    return synthetic_priority(m.field.box, m.virtual_field.ground_cell, m.importance.seed)
