"""Priority map from a multispectral orthomosaic (seed section 3).

Chain: canopy segmentation -> closing (flat disk, r = 5 px) -> opening (r = 10 px)
-> averaging filter with a circular kernel -> rescale to 0..255 -> resample into
the field frame at the mission cell size. Disks follow x^2 + y^2 <= r^2.

Nodata is carried through every step: morphology treats nodata as neutral
(background for dilation, foreground for erosion) and the averaging filter is a
normalised convolution over valid pixels only, so nothing bleeds in at the
field edge. Pixel-radius steps run in a metric CRS; a geographic input is
reprojected to its UTM zone first. The output raster's pixel grid *is* the
field frame: columns along x (across the rows), rows along y (along the crop
rows, top = far end), stored with a rotated affine transform and tags
FIELD_ORIGIN (lat, lon of the field corner) and FIELD_HEADING_DEG (bearing of
the rows, clockwise from grid north).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .priority import PriorityError

NODATA_OUT = -9999.0


def disk(radius: int) -> np.ndarray:
    """Flat disk structuring element: the pixels with x^2 + y^2 <= r^2."""
    y, x = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    return (x * x + y * y <= radius * radius).astype(np.uint8)


@dataclass
class Raster:
    """Bands (or a single layer) on a metric grid, with the valid-pixel mask."""

    data: dict[str, np.ndarray]
    valid: np.ndarray
    crs: Any              # rasterio.crs.CRS
    transform: Any        # affine.Affine
    path: Path

    @property
    def pixel(self) -> float:
        return math.hypot(self.transform.a, self.transform.d)


def utm_crs(lat: float, lon: float) -> str:
    """The UTM zone of a point, as an EPSG code."""
    zone = int((lon + 180) // 6) + 1
    return f"EPSG:{(32600 if lat >= 0 else 32700) + zone}"


def utm_for(crs, transform, shape) -> str:
    """The UTM zone of a raster's centre."""
    from pyproj import Transformer

    h, w = shape
    x, y = transform @ (w / 2, h / 2)
    lon, lat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(x, y)
    return utm_crs(lat, lon)


def read_raster(path: str | Path, bands: list[str] | None = None) -> Raster:
    """Read an orthomosaic (named bands) or a single-layer mask; reproject to UTM if geographic."""
    import rasterio

    path = Path(path)
    if not path.exists():
        raise PriorityError(f"{path}: file not found")
    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise PriorityError(f"{path}: not a readable raster: {e}") from None
    with ds:
        if ds.crs is None:
            raise PriorityError(f"{path}: the raster has no CRS")
        names = bands or ["mask"]
        if ds.count < len(names):
            raise PriorityError(f"{path}: {ds.count} band(s), but --bands names {len(names)}: {','.join(names)}")
        arr = ds.read(list(range(1, len(names) + 1)), masked=True)
        valid = ~np.any(np.ma.getmaskarray(arr), axis=0)
        data = arr.filled(np.nan).astype(np.float32) if bands else arr.filled(0).astype(np.float32)
        valid &= np.all(np.isfinite(data), axis=0)
        if not valid.any():
            raise PriorityError(f"{path}: every pixel is nodata or NaN")
        r = Raster({n: data[i] for i, n in enumerate(names)}, valid, ds.crs, ds.transform, path)
    if not r.crs.is_projected:
        r = _reproject(r, utm_for(r.crs, r.transform, valid.shape), nearest=not bands)
    return r


def _reproject(r: Raster, dst_crs: str, nearest: bool) -> Raster:
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    h, w = r.valid.shape
    left, top = r.transform @ (0, 0)
    right, bottom = r.transform @ (w, h)
    t, dw, dh = calculate_default_transform(r.crs, dst_crs, w, h, left=min(left, right), bottom=min(top, bottom),
                                            right=max(left, right), top=max(top, bottom))
    out = {}
    kind = Resampling.nearest if nearest else Resampling.bilinear
    for name, a in r.data.items():
        src = np.where(r.valid, a, np.nan).astype(np.float32)
        dst = np.full((dh, dw), np.nan, np.float32)
        reproject(src, dst, src_transform=r.transform, src_crs=r.crs, dst_transform=t, dst_crs=dst_crs,
                  src_nodata=np.nan, dst_nodata=np.nan, resampling=kind)
        out[name] = dst
    valid = np.all([np.isfinite(a) for a in out.values()], axis=0)
    from rasterio.crs import CRS
    return Raster({k: np.nan_to_num(v) for k, v in out.items()}, valid, CRS.from_user_input(dst_crs), t, r.path)


def segment_ndvi_otsu(r: Raster, index: str = "ndvi") -> np.ndarray:
    """Canopy where NDVI (Red, NIR) or NDRE (RedEdge, NIR) exceeds Otsu's threshold on valid pixels."""
    red = r.data["RE"] if index == "ndre" else r.data["R"]
    nir = r.data["NIR"]
    with np.errstate(invalid="ignore", divide="ignore"):
        vi = (nir - red) / (nir + red)
    ok = r.valid & np.isfinite(vi)
    if ok.sum() < 16:
        raise PriorityError(f"{r.path}: too few valid pixels for a vegetation index")
    v = np.clip(vi[ok], -1, 1)
    if np.percentile(v, 99) - np.percentile(v, 1) < 0.05:
        raise PriorityError(f"{r.path}: no canopy found: the {index.upper()} is uniform "
                            f"({np.median(v):.2f}), nothing to tell canopy from ground")
    u8 = np.round((v + 1) * 127.5).astype(np.uint8).reshape(-1, 1)
    th, _ = cv2.threshold(u8, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    canopy = np.zeros(vi.shape, bool)
    canopy[ok] = vi[ok] > th / 127.5 - 1
    return canopy


def _dilate(m: np.ndarray, valid: np.ndarray, k: np.ndarray) -> np.ndarray:
    return cv2.dilate((m & valid).astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


def _erode(m: np.ndarray, valid: np.ndarray, k: np.ndarray) -> np.ndarray:
    return cv2.erode((m | ~valid).astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=1) > 0


def refine(canopy: np.ndarray, valid: np.ndarray, close_radius: int = 5, open_radius: int = 10) -> np.ndarray:
    """Closing then opening with flat disks, nodata neutral; the result is False outside valid."""
    kc, ko = disk(close_radius), disk(open_radius)
    m = _erode(_dilate(canopy, valid, kc), valid, kc)
    m = _dilate(_erode(m, valid, ko) & valid, valid, ko)
    return m & valid


def mean_filter(mask: np.ndarray, valid: np.ndarray, radius: int) -> np.ndarray:
    """Average over the valid pixels of a circular window (normalised convolution); NaN outside valid."""
    k = disk(radius).astype(np.float32)
    num = cv2.filter2D((mask & valid).astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    den = cv2.filter2D(valid.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    return np.where(valid, out, np.nan)


def rescale(v: np.ndarray) -> np.ndarray:
    lo, hi = np.nanmin(v), np.nanmax(v)
    return (v - lo) / (hi - lo) * 255.0 if hi > lo else np.where(np.isfinite(v), 255.0, np.nan)


def row_heading(mask: np.ndarray, valid: np.ndarray, transform, max_side: int = 512, pad: int = 4) -> float:
    """Bearing of the crop rows (degrees clockwise from grid north, in [0, 180)).

    The rows are the strongest periodic structure of the canopy mask: the peak of
    its 2-D power spectrum (zero-padded, sub-bin refined) gives the row normal.
    """
    scale = min(1.0, max_side / max(mask.shape))
    m: np.ndarray = np.where(valid, mask.astype(np.float32) - mask[valid].mean(), 0.0).astype(np.float32)
    if scale < 1:
        m = cv2.resize(m, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    h, w = m.shape
    win = np.outer(np.hanning(h), np.hanning(w)).astype(np.float32)
    n = int(2 ** math.ceil(math.log2(max(h, w) * pad)))
    P = np.abs(np.fft.fftshift(np.fft.fft2(m * win, s=(n, n)))) ** 2
    fy, fx = np.meshgrid(np.fft.fftshift(np.fft.fftfreq(n)), np.fft.fftshift(np.fft.fftfreq(n)), indexing="ij")
    r = np.hypot(fx, fy)
    P[r < 2.0 / max(h, w)] = 0       # below two periods across the image: not rows
    iy, ix = np.unravel_index(np.argmax(P), P.shape)
    # parabolic refinement of the peak
    def sub(a, i, axis):
        if 0 < i < n - 1:
            l_, c_, r_ = (a[i - 1, ix], a[i, ix], a[i + 1, ix]) if axis == 0 else (a[iy, i - 1], a[iy, i], a[iy, i + 1])
            den = l_ - 2 * c_ + r_
            return i + (0.5 * (l_ - r_) / den if den != 0 else 0.0)
        return float(i)
    gy = np.interp(sub(P, iy, 0), np.arange(n), fy[:, 0])
    gx = np.interp(sub(P, ix, 1), np.arange(n), fx[0, :])
    # a pixel frequency k maps to the ground frequency A^-T k (A: pixel -> ground); that is the row normal
    A = np.array([[transform.a, transform.b], [transform.d, transform.e]])
    nE, nN = np.linalg.inv(A).T @ np.array([gx, gy])
    # the rows run perpendicular to it: direction (-nN, nE), bearing atan2(east, north)
    return math.degrees(math.atan2(-nN, nE)) % 180.0


@dataclass
class FieldGrid:
    transform: Any             # rotated affine: pixel (col, row) -> metric CRS
    shape: tuple[int, int]     # (rows, cols): rows along y, cols along x
    heading: float             # degrees
    origin_xy: tuple[float, float]   # metric coordinates of the field corner (x = 0, y = 0)
    extent: tuple[float, float]      # (width across rows, length along rows), m


def field_grid(valid: np.ndarray, transform, heading: float, cell: float) -> FieldGrid:
    """The smallest field-frame grid of ``cell`` metres covering the valid pixels."""
    from affine import Affine

    rows, cols = np.nonzero(valid)
    # pixel corners of the valid pixels (enough: every corner of the bounding pixels)
    E, N = transform @ (np.concatenate([cols, cols + 1]), np.concatenate([rows, rows + 1]))
    th = math.radians(heading)
    c, s = math.cos(th), math.sin(th)
    x = E * c - N * s
    y = E * s + N * c
    x0, x1, y0, y1 = x.min(), x.max(), y.min(), y.max()
    nx = int(math.ceil((x1 - x0) / cell))
    ny = int(math.ceil((y1 - y0) / cell))
    # field (x, y) -> metric: E = x c + y s, N = -x s + y c
    oE, oN = x0 * c + y0 * s, -x0 * s + y0 * c
    top = y0 + ny * cell                     # pixel row 0 is the far end
    tE, tN = x0 * c + top * s, -x0 * s + top * c
    t = Affine(cell * c, -cell * s, tE, -cell * s, -cell * c, tN)
    return FieldGrid(t, (ny, nx), heading, (oE, oN), (nx * cell, ny * cell))


def resample_to_field(values: np.ndarray, valid: np.ndarray, r: Raster, fg: FieldGrid) -> np.ndarray:
    from rasterio.warp import Resampling, reproject

    src = np.where(valid, values, np.nan).astype(np.float32)
    dst = np.full(fg.shape, np.nan, np.float32)
    reproject(src, dst, src_transform=r.transform, src_crs=r.crs, dst_transform=fg.transform, dst_crs=r.crs,
              src_nodata=np.nan, dst_nodata=np.nan, resampling=Resampling.average)
    return dst


@dataclass
class PriorityResult:
    priority: np.ndarray       # field grid, NaN outside
    grid: FieldGrid
    origin_latlon: tuple[float, float]
    raw: np.ndarray            # source grid stages, for the figure
    refined: np.ndarray
    smooth: np.ndarray
    source: Raster


def build_priority(r: Raster, canopy: np.ndarray, cell: float = 0.3, close_radius: int = 5,
                   open_radius: int = 10, mean_radius: int = 10) -> PriorityResult:
    from pyproj import Transformer

    valid = r.valid
    if canopy[valid].mean() < 1e-3:
        raise PriorityError(f"{r.path}: no canopy found ({100 * canopy[valid].mean():.3f} % of the valid pixels)")
    refined = refine(canopy, valid, close_radius, open_radius)
    if not refined.any():
        raise PriorityError(f"{r.path}: the canopy vanished under the opening (radius {open_radius} px); "
                            "use a smaller --open-radius")
    smooth = rescale(mean_filter(refined, valid, mean_radius))
    heading = row_heading(refined, valid, r.transform)
    fg = field_grid(valid, r.transform, heading, cell)
    pr = resample_to_field(smooth, valid, r, fg)
    lon, lat = Transformer.from_crs(r.crs, "EPSG:4326", always_xy=True).transform(*fg.origin_xy)
    return PriorityResult(pr, fg, (lat, lon), canopy, refined, smooth, r)


def mask_canopy(r: Raster) -> np.ndarray:
    """A user's canopy mask: 0 ground, 1 canopy (nodata already masked); anything else is refused."""
    m = r.data["mask"]
    vals = np.unique(m[r.valid])
    bad = [v for v in vals if v not in (0, 1)]
    if bad:
        shown = ", ".join(f"{v:g}" for v in bad[:5])
        raise PriorityError(f"{r.path}: a canopy mask holds 0 (ground) and 1 (canopy) and nodata; found {shown}")
    return (m == 1) & r.valid


def write_priority(path: str | Path, res: PriorityResult) -> None:
    import rasterio

    fg = res.grid
    data = np.where(np.isfinite(res.priority), res.priority, NODATA_OUT).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=fg.shape[1], height=fg.shape[0], count=1, dtype="float32",
                       crs=res.source.crs, transform=fg.transform, nodata=NODATA_OUT, compress="deflate") as ds:
        ds.write(data, 1)
        ds.update_tags(FIELD_ORIGIN=f"{res.origin_latlon[0]:.8f},{res.origin_latlon[1]:.8f}",
                       FIELD_HEADING_DEG=f"{fg.heading:.3f}", FIELD_EXTENT_M=f"{fg.extent[0]:.3f},{fg.extent[1]:.3f}",
                       CELL_M=f"{math.hypot(fg.transform.a, fg.transform.d):.4f}")
        ds.set_band_description(1, "priority 0..255")


def figure(path: str | Path, res: PriorityResult) -> None:
    """The seed's four panels: orthomosaic zoom, raw categorical map, refined map, priority map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = res.source
    h, w = r.valid.shape
    zh, zw = slice(h // 4, h // 4 + max(h // 3, 1)), slice(w // 4, w // 4 + max(w // 3, 1))
    fig, ax = plt.subplots(1, 4, figsize=(14, 4))
    if {"NIR", "R", "G"} <= set(r.data):
        rgb = np.stack([r.data["NIR"], r.data["R"], r.data["G"]], -1)[zh, zw]
        rgb = np.clip(rgb / np.nanpercentile(rgb, 99, axis=(0, 1)), 0, 1)
        ax[0].imshow(np.where(r.valid[zh, zw, None], rgb, 1.0))
        ax[0].set_title("(a) orthomosaic zoom (NIR-R-G)")
    else:
        ax[0].imshow(np.where(r.valid[zh, zw], res.raw[zh, zw], np.nan), cmap="Greens")
        ax[0].set_title("(a) canopy mask zoom")
    ax[1].imshow(np.where(r.valid, res.raw, np.nan), cmap="Greens", interpolation="nearest")
    ax[1].set_title("(b) raw categorical map")
    ax[2].imshow(np.where(r.valid, res.refined, np.nan), cmap="Greens", interpolation="nearest")
    ax[2].set_title("(c) refined map")
    im = ax[3].imshow(res.priority, cmap="viridis")
    ax[3].set_title(f"(d) priority map, field frame\n(rows along y, heading {res.grid.heading:.1f} deg)")
    fig.colorbar(im, ax=ax[3], shrink=0.8)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
