"""The field frame: local Cartesian, anchored at a geodetic point, y along the rows (heading), z up.

heading is the bearing of +y clockwise from north; +x points 90 degrees to
its right, so with heading 0 the frame is plain East-North-Up.
"""
from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike
from pyproj import Transformer


@functools.lru_cache(maxsize=1024)
def _topocentric(origin: tuple[float, float, float]) -> Transformer:
    """WGS84 (lat, lon, h) -> East-North-Up metres at ``origin``: PROJ's exact topocentric conversion. The
    emulator converts every vehicle's position reports with it, so speed counts: 5 us a point each way, where
    pymap3d's inverse takes 250 us in Python (20 emulated vehicles fell behind real time on it)."""
    lat0, lon0, h0 = origin
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=cart +ellps=WGS84 +step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} "
        f"+h_0={h0!r}")


def _convert(a: ArrayLike, b: ArrayLike, c: ArrayLike, origin: tuple[float, float, float], direction: str) -> tuple:
    lat0, lon0, h0 = origin
    t = _topocentric((float(lat0), float(lon0), float(h0)))
    if all(isinstance(v, float | int) for v in (a, b, c)):
        return t.transform(a, b, c, direction=direction)
    a, b, c = (np.array(v, dtype=float) for v in np.broadcast_arrays(a, b, c))   # PROJ wants equal shapes
    return t.transform(a, b, c, direction=direction)


def geodetic_to_enu(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike, origin: tuple[float, float, float]) -> tuple:
    """East, north, up (m) of WGS84 points (degrees, m above the ellipsoid) from ``origin`` (lat, lon, alt);
    scalars or arrays that broadcast."""
    return _convert(lat, lon, alt, origin, "FORWARD")


def enu_to_geodetic(e: ArrayLike, n: ArrayLike, u: ArrayLike, origin: tuple[float, float, float]) -> tuple:
    """The inverse of geodetic_to_enu: (lat, lon, alt)."""
    return _convert(e, n, u, origin, "INVERSE")


class FieldFrame:
    def __init__(self, origin: tuple[float, float, float], heading_deg: float = 0.0):
        lat, lon, alt = origin
        self.origin = (float(lat), float(lon), float(alt))
        self.heading = math.radians(heading_deg)
        c, s = math.cos(self.heading), math.sin(self.heading)
        # rows: field (x, y) -> (east, north)
        self._R = np.array([[c, s], [-s, c]])

    def to_field(self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> np.ndarray:
        """(..., 3) field coordinates (x, y, z up) of WGS84 points."""
        e, n, u = geodetic_to_enu(lat, lon, alt, self.origin)
        en = np.stack([np.asarray(e, float), np.asarray(n, float)], axis=-1)
        xy = en @ self._R        # inverse rotation (R is orthonormal)
        return np.concatenate([xy, np.asarray(u, float)[..., None]], axis=-1)

    def to_geodetic(self, x: ArrayLike, y: ArrayLike, z: ArrayLike = 0.0) -> tuple:
        en = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=-1) @ self._R.T
        return enu_to_geodetic(en[..., 0], en[..., 1], z, self.origin)

    def velocity_to_ned(self, v_xy: np.ndarray) -> np.ndarray:
        """(N, 2) field-frame velocities -> (N, 2) (north, east)."""
        en = np.asarray(v_xy, float) @ self._R.T
        return en[:, ::-1]

    def velocity_from_ned(self, v_ne: np.ndarray) -> np.ndarray:
        en = np.asarray(v_ne, float)[:, ::-1]
        return en @ self._R


def spaced_homes(n: int, home: tuple[float, float, float], spacing: float) -> list[tuple[float, float, float]]:
    """Vehicle i's home ``i * spacing`` metres east of ``home`` (the emulator's and px4-sitl's layout)."""
    return [tuple(float(v) for v in enu_to_geodetic(i * spacing, 0.0, 0.0, home))  # type: ignore[misc]
            for i in range(n)]
