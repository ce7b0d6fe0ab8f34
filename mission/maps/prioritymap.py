"""Priority map from an orthomosaic (Mammarella et al. 2022, section 3).

Chain: canopy segmentation -> closing (flat disk) -> opening -> averaging filter
with a circular kernel -> rescale to 0..255 -> the field frame at the mission
cell size. Disks follow x^2 + y^2 <= r^2. The radii are ground distances (the
paper's 5, 10 and 10 px at 1.75 cm), turned into pixels of each raster's own
size, so a 3 cm or a 20 cm orthomosaic is refined as the paper's was.

Nodata is carried through every step: morphology treats nodata as neutral
(background for dilation, foreground for erosion) and the averaging filter is a
normalised convolution over valid pixels only, so nothing bleeds in at the
field edge. Pixel-radius steps run in a metric CRS; a geographic input is
warped to its UTM zone (``mission.maps.ortho``). The output raster's pixel grid *is* the
field frame: columns along x (across the rows), rows along y (along the crop
rows, top = far end), stored with a rotated affine transform and tags
FIELD_ORIGIN (lat, lon of the field corner) and FIELD_HEADING_DEG (bearing of
the rows, clockwise from grid north).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mission.maps.ortho import Ortho, Raster
from mission.maps.priority import PriorityError

NODATA_OUT = -9999.0
SAMPLE_SIDE = 6144      # rasters up to this side are processed whole (the paper's 5,600 px); larger ones by windows


def disk(radius: int) -> np.ndarray:
    """Flat disk structuring element: the pixels with x^2 + y^2 <= r^2."""
    y, x = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    return (x * x + y * y <= radius * radius).astype(np.uint8)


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


def row_heading(mask: np.ndarray, valid: np.ndarray, transform: Any, max_side: int = 512,
                pad: int = 4) -> float:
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
    def sub(a: np.ndarray, i: int | np.integer, axis: int) -> float:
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


def field_grid(valid: np.ndarray, transform: Any, heading: float, cell: float) -> FieldGrid:
    """The smallest field-frame grid of ``cell`` metres covering the valid pixels."""
    from affine import Affine

    # the extremes lie on the footprint's boundary: the corners of its edge pixels are enough
    inner = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                      borderValue=0) > 0
    rows, cols = np.nonzero(valid & ~inner)
    cc = np.concatenate([cols, cols + 1, cols, cols + 1]).astype(np.float64)
    rr = np.concatenate([rows, rows, rows + 1, rows + 1]).astype(np.float64)
    t = transform
    E, N = t.a * cc + t.b * rr + t.c, t.d * cc + t.e * rr + t.f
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


@dataclass(frozen=True)
class Radii:
    """The refinement's radii on the ground, m: the paper's 5, 10 and 10 px at its 1.75 cm pixels."""

    closing_m: float = 0.0875
    opening_m: float = 0.175
    average_m: float = 0.175

    def pixels(self, pixel: float) -> tuple[int, int, int]:
        """Closing, opening and averaging radii in pixels of ``pixel`` metres (averaging at least 1)."""
        px = lambda m: math.floor(m / pixel + 0.5 + 1e-9)       # half up, whatever the float error
        return px(self.closing_m), px(self.opening_m), max(1, px(self.average_m))

    def describe(self, pixel: float) -> str:
        rc, ro, ra = self.pixels(pixel)
        return (f"closing {100 * self.closing_m:.2f} cm ({rc} px), opening {100 * self.opening_m:.2f} cm ({ro} px), "
                f"averaging {100 * self.average_m:.2f} cm ({ra} px) at {100 * pixel:.2f} cm per px")


Segmenter = Callable[[Raster], np.ndarray]


@dataclass
class PriorityResult:
    priority: np.ndarray       # field grid, NaN outside
    grid: FieldGrid
    origin_latlon: tuple[float, float]
    sample: Raster             # the raster (or its decimated sample) and its stages, for the figure
    raw: np.ndarray
    refined: np.ndarray
    radii: str                 # the refinement as applied, m and px
    windows: int


def _field_mean(fg: FieldGrid, src_transform: Any, values: np.ndarray, valid: np.ndarray, pixel: float,
                acc: tuple[np.ndarray, np.ndarray], rows_per_chunk: int = 256) -> None:
    """Accumulate valid pixels into the field cells their area falls in (k x k sub-points per pixel).

    Sub-points keep the valid share of a cell exact when the pixels are not much
    finer than the cells (a 20 cm raster into 30 cm cells). Rows go in chunks so
    the coordinate arrays stay small.
    """
    ny, nx = fg.shape
    cell = math.hypot(fg.transform.a, fg.transform.d)
    k = max(1, math.ceil(2 * pixel / cell))
    M = ~fg.transform @ src_transform           # source pixel -> field-grid pixel
    for r0 in range(0, valid.shape[0], rows_per_chunk):
        rows, cols = np.nonzero(valid[r0:r0 + rows_per_chunk])
        v = values[r0 + rows, cols].astype(np.float64)
        rows = rows + r0
        for i in range(k):
            for j in range(k):
                c = cols + (j + 0.5) / k
                r = rows + (i + 0.5) / k
                fc = np.floor(M.a * c + M.b * r + M.c).astype(np.int64)
                fr = np.floor(M.d * c + M.e * r + M.f).astype(np.int64)
                ok = (fc >= 0) & (fc < nx) & (fr >= 0) & (fr < ny)
                idx = fr[ok] * nx + fc[ok]
                acc[0][:] += np.bincount(idx, weights=v[ok], minlength=nx * ny) / (k * k)
                acc[1][:] += np.bincount(idx, minlength=nx * ny) / (k * k)


def build_priority(src: Ortho, segment: Segmenter, cell: float = 0.3, radii: Radii = Radii(),
                   tile: int = 2048, sample_side: int = SAMPLE_SIDE,
                   progress: Callable[[int, int], None] | None = None) -> PriorityResult:
    """The paper's chain, window by window; row heading and extent from one decimated sample.

    Every step is local (morphology and averaging reach ``halo`` pixels), so windows
    read with that halo give exactly what the whole raster would. A field cell is
    valid when at least half of its ground area has valid source pixels.
    """
    from pyproj import Transformer

    sample = src.sample(sample_side)
    if not sample.valid.any():
        raise PriorityError(f"{src.path}: every pixel is nodata or NaN")
    raw = segment(sample)
    if raw[sample.valid].mean() < 1e-3:
        raise PriorityError(f"{src.path}: no canopy found ({100 * raw[sample.valid].mean():.3f} % of the valid pixels)")
    exact = sample.valid.shape == src.shape
    s_rc, s_ro, _ = radii.pixels(sample.pixel)
    refined = refine(raw, sample.valid, s_rc, s_ro)
    if not refined.any():
        raise PriorityError(f"{src.path}: the canopy vanished under the opening ({100 * radii.opening_m:.1f} cm); "
                            "use a smaller --opening-m")
    heading = row_heading(refined, sample.valid, sample.transform)
    foot = sample.valid if exact else cv2.dilate(sample.valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    fg = field_grid(foot, sample.transform, heading, cell)
    rc, ro, ra = radii.pixels(src.pixel)
    ny, nx = fg.shape
    acc = (np.zeros(nx * ny), np.zeros(nx * ny))
    lo, hi = math.inf, -math.inf
    if exact:       # the sample is the raster: one window, its refinement already done
        sm = mean_filter(refined, sample.valid, ra)
        lo, hi = float(np.nanmin(sm)), float(np.nanmax(sm))
        _field_mean(fg, src.transform, sm, sample.valid, src.pixel, acc)
        starts = [(0, 0)]
        if progress:
            progress(1, 1)
    else:
        halo = 2 * (rc + ro) + ra + 1
        h, w = src.shape
        starts = [(r0, c0) for r0 in range(0, h, tile) for c0 in range(0, w, tile)]
        for n, (r0, c0) in enumerate(starts):
            th, tw = min(tile, h - r0), min(tile, w - c0)
            win = src.window(r0 - halo, c0 - halo, th + 2 * halo, tw + 2 * halo)
            core = (slice(halo, halo + th), slice(halo, halo + tw))
            if win.valid[core].any():
                sm = mean_filter(refine(segment(win), win.valid, rc, ro), win.valid, ra)[core]
                ok = win.valid[core]
                lo, hi = min(lo, float(sm[ok].min())), max(hi, float(sm[ok].max()))
                _field_mean(fg, src.transform @ src.transform.translation(c0, r0), sm, ok, src.pixel, acc)
            if progress:
                progress(n + 1, len(starts))
    need = 0.5 * cell * cell / (src.pixel * src.pixel)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(acc[1] >= need, acc[0] / acc[1], np.nan)
    scaled = (mean - lo) / (hi - lo) * 255.0 if hi > lo else np.where(np.isfinite(mean), 255.0, np.nan)
    lon, lat = Transformer.from_crs(src.crs, "EPSG:4326", always_xy=True).transform(*fg.origin_xy)
    return PriorityResult(scaled.reshape(ny, nx).astype(np.float32), fg, (lat, lon), sample, raw, refined,
                          radii.describe(src.pixel), len(starts))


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
                       crs=res.sample.crs, transform=fg.transform, nodata=NODATA_OUT, compress="deflate") as ds:
        ds.write(data, 1)
        ds.update_tags(FIELD_ORIGIN=f"{res.origin_latlon[0]:.8f},{res.origin_latlon[1]:.8f}",
                       FIELD_HEADING_DEG=f"{fg.heading:.3f}", FIELD_EXTENT_M=f"{fg.extent[0]:.3f},{fg.extent[1]:.3f}",
                       CELL_M=f"{math.hypot(fg.transform.a, fg.transform.d):.4f}")
        ds.set_band_description(1, "priority 0..255")


def figure(path: str | Path, res: PriorityResult) -> None:
    """The paper's four panels: orthomosaic zoom, raw categorical map, refined map, priority map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = res.sample
    h, w = r.valid.shape
    zh, zw = slice(h // 4, h // 4 + max(h // 3, 1)), slice(w // 4, w // 4 + max(w // 3, 1))
    fig, ax = plt.subplots(1, 4, figsize=(14, 4))
    shown = next((c for c in (("NIR", "R", "G"), ("R", "G", "B")) if set(c) <= set(r.data)), None)
    if shown:
        rgb = np.stack([r.data[b] for b in shown], -1)[zh, zw]
        rgb = np.clip(rgb / np.nanpercentile(rgb, 99, axis=(0, 1)), 0, 1)
        ax[0].imshow(np.where(r.valid[zh, zw, None], rgb, 1.0))
        ax[0].set_title(f"(a) orthomosaic zoom ({'-'.join(shown)})")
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
