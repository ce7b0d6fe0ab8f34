"""Priority rasters as phi(0) on a field-frame ground grid.

Image-like inputs (GeoTIFF, .npy, PNG) have row 0 at the far end of the field
(largest y) and columns along x, as a north-up map of a field whose rows run
north. They are turned into arrays indexed [ix, iy] like every grid here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from mission.coverage.grid import Grid
from mission.errors import FleetBridgeError


class PriorityError(FleetBridgeError, ValueError):
    """A priority raster that cannot be used; the message names the file."""


@dataclass
class PriorityMap:
    grid: Grid            # ground cells in the field frame
    values: np.ndarray    # [ix, iy], >= 0
    origin: tuple[float, float] | None = None   # lat, lon of the field corner, when the raster says
    heading_deg: float | None = None            # bearing of the rows, when the raster says
    nodata: np.ndarray | None = None            # [ix, iy] True where the raster had no data (importance 0)

    def in_nodata(self, points: np.ndarray) -> np.ndarray:
        """Which (x, y) points lie on a nodata cell inside the raster's extent."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if self.nodata is None:
            return np.zeros(len(p), bool)
        g = self.grid
        ix = np.floor((p[:, 0] - g.x0) / g.cx).astype(int)
        iy = np.floor((p[:, 1] - g.y0) / g.cy).astype(int)
        inside = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
        out = np.zeros(len(p), bool)
        out[inside] = self.nodata[ix[inside], iy[inside]]
        return out

    @classmethod
    def from_image(cls, img: np.ndarray, cell: float, x0: float = 0.0, y0: float = 0.0) -> PriorityMap:
        img = np.asarray(img, dtype=float)
        nrow, ncol = img.shape
        return cls(Grid(x0, y0, cell, cell, ncol, nrow), np.ascontiguousarray(img[::-1, :].T))

    def resampled(self, cell: float) -> PriorityMap:
        """Area-averaged onto ``cell``-sized ground cells over the same extent."""
        g = self.grid
        if abs(g.cx - cell) < 1e-9 and abs(g.cy - cell) < 1e-9:
            return self
        nx = max(1, int(round(g.nx * g.cx / cell)))
        ny = max(1, int(round(g.ny * g.cy / cell)))
        interp = cv2.INTER_AREA if cell > g.cx else cv2.INTER_LINEAR
        v = cv2.resize(self.values.astype(np.float32), (ny, nx), interpolation=interp).astype(float)
        grid = Grid(g.x0, g.y0, g.nx * g.cx / nx, g.ny * g.cy / ny, nx, ny)
        nodata = None if self.nodata is None else cv2.resize(
            self.nodata.astype(np.uint8), (ny, nx), interpolation=cv2.INTER_NEAREST) > 0
        return replace(self, grid=grid, values=np.maximum(v, 0.0), nodata=nodata)

    def scaled(self, scale_max: float | None) -> PriorityMap:
        """Rescale so the maximum is ``scale_max`` (None keeps the values)."""
        if scale_max is None:
            return self
        top = float(self.values.max())
        return replace(self, values=self.values * (scale_max / top))


def load_priority(path: str | Path, cell: float | None = None) -> PriorityMap:
    """Read a priority raster; nodata and NaN outside the field count as zero importance."""
    path = Path(path)
    if not path.exists():
        raise PriorityError(f"{path}: priority raster not found")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        pm = _load_geotiff(path)
    elif suffix == ".npy":
        arr = np.load(path)
        if arr.ndim != 2:
            raise PriorityError(f"{path}: expected a 2-D array, got shape {arr.shape}")
        pm = PriorityMap.from_image(arr, _need_cell(path, cell))
    elif suffix == ".png":
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH)
        if img is None:
            raise PriorityError(f"{path}: not a readable PNG")
        pm = PriorityMap.from_image(img, _need_cell(path, cell))
    else:
        raise PriorityError(f"{path}: priority rasters are GeoTIFF (.tif), .npy or .png")
    v = pm.values
    if not np.any(np.isfinite(v)):
        raise PriorityError(f"{path}: no valid values (all nodata or NaN)")
    nodata = ~np.isfinite(v)
    v = np.where(nodata, 0.0, v)
    if np.any(v < 0):
        raise PriorityError(f"{path}: negative priorities (min {v.min():g}); importance must be >= 0")
    if not np.any(v > 0):
        raise PriorityError(f"{path}: the priority map is zero everywhere")
    return replace(pm, values=v, nodata=nodata if nodata.any() else None)


def _need_cell(path: Path, cell: float | None) -> float:
    if cell is None:
        raise PriorityError(f"{path}: an image has no cell size; set importance.raster_cell (metres)")
    return float(cell)


def _load_geotiff(path: Path) -> PriorityMap:
    """A GeoTIFF whose pixel grid is the field frame: north-up, or rotated as `priority-map` writes it."""
    import rasterio

    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise PriorityError(f"{path}: not a readable GeoTIFF: {e}") from None
    with ds:
        if ds.crs is None:
            raise PriorityError(f"{path}: the GeoTIFF has no CRS")
        if not ds.crs.is_projected:
            raise PriorityError(
                f"{path}: CRS {ds.crs} is not metric; run `fleet-bridge priority-map` to produce a field-frame map")
        t = ds.transform
        arr = ds.read(1, masked=True).astype(float).filled(np.nan)
        tags = ds.tags()
    cx, cy = math.hypot(t.a, t.d), math.hypot(t.b, t.e)
    if abs(cx - cy) > 1e-6 * max(cx, cy) or abs(t.a * t.b + t.d * t.e) > 1e-9 * cx * cy:
        raise PriorityError(f"{path}: pixels must be square and axes perpendicular, got transform {tuple(t)[:6]}")
    pm = PriorityMap.from_image(arr, cx)
    if "FIELD_ORIGIN" in tags and "FIELD_HEADING_DEG" in tags:
        lat, lon = (float(v) for v in tags["FIELD_ORIGIN"].split(","))
        pm.origin = (lat, lon)
        pm.heading_deg = float(tags["FIELD_HEADING_DEG"])
    return pm
