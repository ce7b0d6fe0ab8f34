"""When a drone counts as observing: the camera geometry of the model assumes the altitude z_c.

The exposure a drone adds is laid as if it flew at z_c. At a height z_c + dz the
view of a target from elevation theta_v is taken dz cot(theta_v) metres away
from where the model puts it: with the virtual field's lowest elevation bin
edge at 60 degrees that is at most 0.58 m for |dz| = 1 m, 0.58 sigma at the
presets' sigma = 1 m, so the Gaussian sensing still gives 85 % or more of the
modelled exposure. A real hexacopter holds its height to 0.3-1 m (barometer
noise included) and PX4 SIH's estimate wanders by about 1 m at 5 m/s on lanes
(measured, README), so the band is ALTITUDE_GATE = 1 m: a drone at 9.6 m
photographs the canopy and counts. Outside it, or while climbing or sinking
faster than CLIMB_GATE (a take-off climbs at 1.5 m/s), it adds nothing. Flights
and replays apply the same rule, which is what lets a replay of a flight's
logs reproduce the flight's J; the planner flies at z_c exactly.
"""
from __future__ import annotations

import numpy as np

ALTITUDE_GATE = 1.0     # m
CLIMB_GATE = 1.0        # m/s


def observing(z: np.ndarray, vz: np.ndarray, z_c: float) -> np.ndarray:
    z = np.nan_to_num(np.asarray(z, float), nan=-1e9)
    vz = np.nan_to_num(np.asarray(vz, float), nan=1e9)
    return (np.abs(z - z_c) <= ALTITUDE_GATE) & (np.abs(vz) <= CLIMB_GATE)
