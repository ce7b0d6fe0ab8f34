"""Orthomosaics as users have them, read by windows.

Any band layout (multispectral B,G,R,RE,NIR; RGB; RGBA), any nodata convention
(a nodata tag, an alpha band, an internal mask, or a plain value such as black
borders given with ``nodata``), any CRS (a geographic raster is warped to its
UTM zone on the fly). Rasters are never read whole: the chain works on windows
and on one decimated sample (overviews where the file has them), so memory
stays bounded by the window size, not the raster's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mission.maps.priority import PriorityError

BAND_NAMES = ("B", "G", "R", "RE", "NIR", "A")
ALPHA = "A"
CACHE_BYTES = 256 * 2 ** 20


def parse_bands(spec: str) -> list[str]:
    """``--bands`` as band names in file order: known names, no repeats (N is NIR)."""
    names = ["NIR" if b.strip().upper() == "N" else b.strip().upper() for b in spec.split(",")]
    unknown = [b for b in names if b not in BAND_NAMES]
    if unknown or not names:
        raise PriorityError(f"--bands {spec}: unknown band name(s) {','.join(unknown) or '(none)'}; "
                            f"use {','.join(BAND_NAMES)} (A = alpha)")
    seen = {b for b in names if names.count(b) > 1}
    if seen:
        raise PriorityError(f"--bands {spec}: band {','.join(sorted(seen))} named twice")
    return names


@dataclass
class Raster:
    """Bands (or a single layer) of one window on a metric grid, with its valid-pixel mask."""

    data: dict[str, np.ndarray]
    valid: np.ndarray
    crs: Any              # rasterio.crs.CRS
    transform: Any        # affine.Affine: pixel (col, row) -> metric CRS
    path: Path

    @property
    def pixel(self) -> float:
        return pixel_size(self.transform)


def pixel_size(t: Any) -> float:
    """Ground size of a pixel side of an affine transform, m (square pixels assumed; rotation allowed)."""
    return math.sqrt(abs(t.a * t.e - t.b * t.d))


def utm_crs(lat: float, lon: float) -> str:
    """The UTM zone of a point, as an EPSG code."""
    zone = int((lon + 180) // 6) + 1
    return f"EPSG:{(32600 if lat >= 0 else 32700) + zone}"


class Ortho:
    """An open orthomosaic (or single-layer canopy mask): windows and a decimated sample of it.

    ``bands`` names the file's bands in order (None: a single-layer mask). The
    count must match the file, except that a band the file itself marks as
    alpha may be left unnamed. ``nodata`` marks pixels where every band equals
    it (black borders with no tag).
    """

    def __init__(self, path: str | Path, bands: list[str] | None = None, nodata: float | None = None):
        import rasterio
        from rasterio.enums import ColorInterp

        self.path = Path(path)
        if not self.path.exists():
            raise PriorityError(f"{self.path}: file not found")
        # GDAL caches 5 % of the machine's memory by default; the chain reads each block once
        self._env = rasterio.Env(GDAL_CACHEMAX=CACHE_BYTES)
        self._env.__enter__()
        self._samples: dict[int, Raster] = {}
        try:
            self._file = rasterio.open(self.path)
        except rasterio.errors.RasterioIOError as e:
            self._env.__exit__(None, None, None)
            raise PriorityError(f"{self.path}: not a readable raster: {e}") from None
        ds = self._file
        if ds.crs is None:
            self.close()
            raise PriorityError(f"{self.path}: the raster has no CRS")
        names = bands or ["mask"]
        file_alpha = [i + 1 for i, c in enumerate(ds.colorinterp) if c == ColorInterp.alpha]
        if ds.count != len(names) and not (ds.count == len(names) + 1 and file_alpha == [ds.count]):
            self.close()
            raise PriorityError(f"{self.path}: {ds.count} band(s), but --bands names {len(names)}: {','.join(names)}"
                                " (name every band in file order)")
        self.names = [n for n in names if n != ALPHA]
        self.indexes = [i + 1 for i, n in enumerate(names) if n != ALPHA]
        self.alpha = names.index(ALPHA) + 1 if ALPHA in names else None
        self.nodata = nodata
        self.is_mask = bands is None
        self.ds: Any = ds
        if not ds.crs.is_projected:
            from rasterio.enums import Resampling
            from rasterio.vrt import WarpedVRT

            dst = utm_crs(*self._centre_latlon())
            self.ds = WarpedVRT(ds, crs=dst, add_alpha=ds.nodata is None and self.alpha is None and not file_alpha,
                                resampling=Resampling.nearest if self.is_mask else Resampling.bilinear)
        self.crs = self.ds.crs
        self.transform = self.ds.transform
        self.shape: tuple[int, int] = (self.ds.height, self.ds.width)

    def _centre_latlon(self) -> tuple[float, float]:
        from pyproj import Transformer

        ds = self._file
        x, y = ds.transform @ (ds.width / 2, ds.height / 2)
        lon, lat = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(x, y)
        return lat, lon

    @property
    def pixel(self) -> float:
        return pixel_size(self.transform)

    def close(self) -> None:
        if getattr(self, "ds", None) is not None and self.ds is not self._file:
            self.ds.close()
        self._file.close()
        self._env.__exit__(None, None, None)

    def __enter__(self) -> Ortho:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _validity(self, data: np.ndarray, masks: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
        valid = np.all(masks > 0, axis=0) & np.all(np.isfinite(data), axis=0)
        if alpha is not None:
            valid &= alpha > 0
        if self.nodata is not None:
            valid &= ~np.all(data == self.nodata, axis=0)
        return valid

    def _raster(self, data: np.ndarray, valid: np.ndarray, transform: Any) -> Raster:
        data[:, ~valid] = 0.0 if self.is_mask else np.nan        # in place: windows are large
        return Raster({n: data[i] for i, n in enumerate(self.names)}, valid, self.crs, transform, self.path)

    def window(self, row0: int, col0: int, height: int, width: int) -> Raster:
        """Pixels [row0, row0 + height) x [col0, col0 + width); outside the raster is nodata."""
        from rasterio.windows import Window

        h, w = self.shape
        r0, c0 = max(row0, 0), max(col0, 0)
        r1, c1 = min(row0 + height, h), min(col0 + width, w)
        t = self.transform @ self.transform.translation(col0, row0)
        if r1 <= r0 or c1 <= c0:
            return self._raster(np.zeros((len(self.names), height, width), np.float32),
                                np.zeros((height, width), bool), t)
        win = Window(c0, r0, c1 - c0, r1 - r0)
        d = self.ds.read(self.indexes, window=win, out_dtype=np.float32)
        valid = self._validity(d, self.ds.read_masks(self.indexes, window=win),
                               self.ds.read(self.alpha, window=win) if self.alpha else None)
        if (r0, c0, r1, c1) != (row0, col0, row0 + height, col0 + width):     # part outside: pad as nodata
            sl = (slice(r0 - row0, r1 - row0), slice(c0 - col0, c1 - col0))
            data = np.zeros((len(self.names), height, width), np.float32)
            full = np.zeros((height, width), bool)
            data[(slice(None), *sl)] = d
            full[sl] = valid
            d, valid = data, full
        return self._raster(d, valid, t)

    def sample(self, max_side: int) -> Raster:
        """The whole raster at most ``max_side`` px on a side (exact when it already fits).

        Bands are area-averaged (GDAL uses the file's overviews); a sample pixel is
        valid only where every source pixel under it is. Read once, then kept.
        """
        if max_side not in self._samples:
            self._samples[max_side] = self._sample(max_side)
        return self._samples[max_side]

    def _sample(self, max_side: int) -> Raster:
        from rasterio.enums import Resampling

        h, w = self.shape
        f = max(1.0, max(h, w) / max_side)
        if f == 1.0:
            return self.window(0, 0, h, w)
        oh, ow = max(1, round(h / f)), max(1, round(w / f))
        kind = Resampling.nearest if self.is_mask else Resampling.average
        d = self.ds.read(self.indexes, out_shape=(len(self.indexes), oh, ow), resampling=kind).astype(np.float32)
        # a sample pixel is valid where its whole area is: the averaged mask (and alpha) stays at 255
        m = self.ds.read_masks(self.indexes, out_shape=(len(self.indexes), oh, ow), resampling=Resampling.average)
        m = np.where(m >= 254, 255, 0)
        a = self.ds.read(self.alpha, out_shape=(oh, ow), resampling=Resampling.average) if self.alpha else None
        if a is not None:
            a = np.where(a >= 254, 255, 0)
        t = self.transform @ self.transform.scale(w / ow, h / oh)
        return self._raster(d, self._validity(d, m, a), t)


def read_raster(path: str | Path, bands: list[str] | None = None, nodata: float | None = None) -> Raster:
    """A whole raster in memory (small rasters: training, tests); the chain itself reads by windows."""
    with Ortho(path, bands, nodata) as o:
        r = o.window(0, 0, *o.shape)
    if not r.valid.any():
        raise PriorityError(f"{r.path}: every pixel is nodata or NaN")
    return r
