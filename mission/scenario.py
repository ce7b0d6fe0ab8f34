"""Everything a mission needs, built once from a Mission and its initial importance.

The drone grid tiles the flight box: the target field grown by the flight
margin, which by default is the viewpoint reach (z_c - z) cot(theta_v,min), so
that no virtual-field mass falls outside (docs/model.md, Importance: at most 0.5 %). The paper's
80 x 130 grid (0.75 m x 0.77 m) covers the field only and would drop about 5 %
of the mass of a uniform field; the cell size is kept, the grid is padded.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mission.coverage.controller import CoverageController, safety_filter
from mission.coverage.geometry import closest_pair
from mission.coverage.grid import Box, Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import Stencil
from mission.coverage.nominal import CentroidNominal
from mission.coverage.step import CoverageStep, Dynamics
from mission.coverage.viewpoints import AngleBins, Compression, VirtualField
from mission.maps.priority import PriorityMap
from mission.plans.planner import Choice, choose, survey
from mission.plans.survey import Footprint, Pattern

from .config import FlightConfig, Mission, MissionError


@dataclass
class Scenario:
    mission: Mission
    field: Box
    flight_box: Box
    grid: Grid
    vfield: VirtualField | None
    compression: Compression
    state: ImportanceState
    stencil: Stencil
    controller: CoverageController
    plan: Choice | None = None          # the lane plan the controller follows: chosen, or a survey
    warnings: list[str] = dataclasses.field(default_factory=list)   # what the user should hear before flying

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.mission.fleet.start, dtype=float)

    def footprint(self) -> Footprint:
        """Where the field has importance (priority > 0 on the ground, else psi0 > 0): what a survey covers."""
        if self.vfield is not None:
            return Footprint(self.vfield.ground, self.vfield.phi0 > 0)
        return Footprint(self.grid, self.compression.psi0 > 0)

    def plan_flight(self, progress: Callable[[str], None] | None = None,
                    dynamics: Callable[[], Dynamics] | None = None, lookahead: float = 0.0,
                    flight: FlightConfig | None = None, missions: dict[str, float] | None = None) -> Choice | None:
        """The plan before take-off, as the mission asks (plan.planner): chosen by simulation from the current
        psi (auto; with the vehicles' ``dynamics``, the ``flight``'s look-ahead and safety filter and the
        autopilot's parameters for lanes flown as ``missions`` when given), a survey, or none (AACC alone).
        Kept for every later step()."""
        p = self.mission.plan
        if self.plan is None and p.planner == "auto":
            self.plan = choose(self, progress, dynamics, lookahead, flight, missions)
        elif self.plan is None and p.planner in ("survey", "crosshatch"):
            pattern: Pattern = "crosshatch" if p.planner == "crosshatch" else "lanes"
            self.plan = survey(self, pattern, p.spacing or 2 * self.mission.sensing.sigma)
        return self.plan

    def step(self) -> CoverageStep:
        """A fresh tick sequence over this scenario's psi (the state is shared, not copied), the chosen
        lane plan (if any) from its first waypoint."""
        m = self.mission
        self.controller.follow(self.plan.plan if self.plan is not None else None, m.run.dt)
        return CoverageStep(self.state, self.stencil, self.controller, self.controller.gamma,
                            m.sensing.sigma, m.sensing.delta, int(round(m.run.snapshot_every / m.run.dt)))


def angle_bins(m: Mission) -> AngleBins:
    vf = m.virtual_field
    return AngleBins(vf.azimuth_bins, vf.elevation_bins, math.radians(vf.elevation_step_deg),
                     math.radians(vf.elevation_top_deg))


def check_start(m: Mission, flight_box: Box) -> None:
    p = np.asarray(m.fleet.start, dtype=float)
    out = ~flight_box.contains(p)
    if np.any(out):
        raise MissionError(f"fleet.start = {p[out].tolist()}: outside the flight box "
                           f"x [{flight_box.x0:g}, {flight_box.x1:g}], y [{flight_box.y0:g}, {flight_box.y1:g}]")
    i, j, d = closest_pair(p)
    if d <= m.controller.d_ca:
        raise MissionError(f"fleet.start: drones {i + 1} and {j + 1} are {d:.3g} m apart, "
                           f"must be more than controller.d_ca = {m.controller.d_ca}")


def _flight_box(m: Mission) -> Box | None:
    """field.flight_box when the mission sets it (any importance source)."""
    fb = m.field.flight_box
    return None if fb is None else Box(*fb)


def build(m: Mission, priority: PriorityMap | None = None,
          psi0: tuple[Grid, np.ndarray] | None = None) -> Scenario:
    """A scenario from a priority map (compressed through the virtual field) or a ready psi0 grid."""
    if (priority is None) == (psi0 is None):
        raise ValueError("give exactly one of priority or psi0")
    vfield = None
    warnings = []
    if priority is not None:
        start = np.asarray(m.fleet.start, dtype=float)
        for i in np.flatnonzero(priority.in_nodata(start[:, :2])):
            warnings.append(f"fleet.start: drone {i + 1} at ({start[i, 0]:g}, {start[i, 1]:g}) m starts in nodata "
                            "of the priority map (no imagery there); check the start positions and the field frame")
        pm = priority.resampled(m.virtual_field.ground_cell).scaled(m.importance.scale_max)
        field_box = pm.grid.box
        flight_box = _flight_box(m) or field_box.expanded(m.flight_margin)
        grid = Grid.covering(flight_box, *m.grid.cell)
        vfield = VirtualField(pm.grid, pm.values, angle_bins(m), m.fleet.z_c, m.virtual_field.target_z)
        comp = vfield.compress(grid)
    else:
        assert psi0 is not None
        grid, values = psi0
        if values.shape != grid.shape:
            raise MissionError(f"importance.psi0: array shape {values.shape} does not match the "
                               f"grid from x, y, cell {grid.shape}")
        field_box = m.field.box
        explicit = _flight_box(m)
        flight_box = explicit or (grid.box if m.field.flight_margin == "auto" else field_box.expanded(m.flight_margin))
        comp = Compression(psi0=np.asarray(values, dtype=float).ravel().copy(),
                           total=float(values.sum()), dropped=0.0)
    check_start(m, flight_box)
    state = ImportanceState(grid, comp.psi0, m.sensing.delta, m.importance.update)
    nominal = CentroidNominal(grid, m.controller.nominal_max) if m.controller.nominal == "centroid" else None
    ctrl = safety_filter(m, flight_box, m.fleet.n, nominal)
    return Scenario(m, field_box, flight_box, grid, vfield, comp, state, Stencil(grid, m.sensing.sigma), ctrl,
                    warnings=warnings)
