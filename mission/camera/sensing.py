"""How much of the modelled exposure a drone adds from the height it really flies: the camera geometry of the
model assumes the altitude z_c.

The exposure is laid as if the drone flew at z_c. From a height z_c + dz, the view of a target at elevation
theta_v is taken dz cot(theta_v) metres from where the model puts it (Mammarella et al. 2022, eq. 4: the
compression zeta(q) shifts with the height). The worst case is the virtual field's lowest elevation bin
edge (60 degrees in the presets: 0.58 m per metre of dz). Two Gaussian footprints of width sigma, d apart,
overlap by exp(-d^2 / (4 sigma^2)), so that share of the drone's exposure is counted and the rest (which fell
on cells next to the modelled ones) is not: at the presets' sigma = 1 m, 92 % at 1 m off z_c, 72 % at 2 m.
Beyond ALTITUDE_BAND (take-off, landing, a vehicle far off its height) nothing counts. It replaces a binary
gate (|dz| <= 1 m and |vz| <= 1 m/s) that threw away every tick a PX4 vehicle spent outside it on a lane
(1-3 % of them, measured) and left stripes that AACC then flew back for; the climb rate is dropped from the
rule, since a camera photographs the canopy while the vehicle corrects its height. Flights and replays apply
the same rule, which is what lets a replay of a flight's logs reproduce the flight's J; the planner flies at
z_c exactly (weight 1).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mission.config import Mission

ALTITUDE_BAND = 2.0     # m off z_c: beyond, a drone adds nothing


def lowest_elevation_deg(top_deg: float, bins: int, step_deg: float) -> float:
    """The lowest elevation bin edge of the virtual field: the view that shifts most with the height."""
    return top_deg - bins * step_deg


def exposure(z: np.ndarray, z_c: float, sigma: float, lowest_deg: float = 60.0) -> np.ndarray:
    """Each drone's share of its modelled exposure, in [0, 1], from its height z (NaN: none)."""
    dz = np.abs(np.nan_to_num(np.asarray(z, float), nan=np.inf) - z_c)
    shift = dz / math.tan(math.radians(max(lowest_deg, 1.0)))
    w = np.exp(-np.minimum(shift, 1e3) ** 2 / (4.0 * sigma * sigma))
    return np.where(dz <= ALTITUDE_BAND, w, 0.0)


def lowest_for(m: Mission) -> float:
    """The mission's worst-case view elevation, for ``exposure`` (m: a mission.config.Mission)."""
    vf = m.virtual_field
    return lowest_elevation_deg(vf.elevation_top_deg, vf.elevation_bins, vf.elevation_step_deg)
