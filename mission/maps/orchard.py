"""Synthetic orchard: tree rows like the paper's field, so everything runs with no input at all.

Rows run along the field frame's y axis, 3.5 m apart; trees stand about 0.9 m
apart along a row with canopies of varying size and some gaps (missing
trees); headlands are left at both ends of the rows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mission.coverage.grid import Box, Grid
from mission.maps.ortho import utm_crs
from mission.maps.priority import PriorityMap
from mission.maps.prioritymap import disk

ROW_SPACING = 3.5
TREE_SPACING = 0.9
CANOPY_RADIUS = (0.8, 1.2)   # hedgerows 1.6-2.4 m wide with 1.1-1.9 m of grass between


@dataclass
class OrchardLayout:
    field: Box
    trees: np.ndarray   # (T, 3): x, y, canopy radius (m)

    @classmethod
    def generate(cls, field: Box, seed: int = 0, row_spacing: float = ROW_SPACING,
                 tree_spacing: float = TREE_SPACING, headland: float = 3.0,
                 gap_rate: float = 0.08, canopy_radius: tuple[float, float] = CANOPY_RADIUS) -> OrchardLayout:
        rng = np.random.default_rng(seed)
        width = field.x1 - field.x0
        n_rows = max(1, int((width - row_spacing / 2) // row_spacing) + 1)
        rows_x = field.x0 + row_spacing / 2 + row_spacing * np.arange(n_rows)
        rows_x = rows_x[rows_x <= field.x1 - row_spacing / 4]
        ys = np.arange(field.y0 + headland, field.y1 - headland + 1e-9, tree_spacing)
        gx, gy = np.meshgrid(rows_x, ys, indexing="ij")
        gx = gx.ravel() + rng.normal(0, 0.05, gx.size)
        gy = gy.ravel() + rng.normal(0, 0.08, gy.size)
        r = rng.uniform(*canopy_radius, gx.size)
        keep = rng.random(gx.size) >= gap_rate
        return cls(field, np.stack([gx[keep], gy[keep], r[keep]], axis=1))

    def canopy(self, cell: float) -> PriorityMap:
        """Canopy mask (1 canopy, 0 ground) rasterised at ``cell`` metres, as a field-frame map."""
        f = self.field
        g = Grid.covering(f, cell, cell)
        img = np.zeros((g.ny, g.nx), np.uint8)          # row 0 = largest y
        col = ((self.trees[:, 0] - f.x0) / cell).astype(int)
        row = ((f.y0 + g.ny * cell - self.trees[:, 1]) / cell).astype(int)
        rad = np.maximum((self.trees[:, 2] / cell).astype(int), 1)
        for c, r_, rr in zip(col, row, rad):
            cv2.circle(img, (int(c), int(r_)), int(rr), 1, thickness=-1)
        return PriorityMap.from_image(img, cell, f.x0, f.y0)


def synthetic_priority(field: Box, cell: float = 0.3, seed: int = 0, fine: float | None = None,
                       blur_radius: float = 0.5, ground_level: float = 0.05) -> PriorityMap:
    """Priority map of a synthetic orchard on a 0..255 scale at ``cell`` metres.

    The canopy mask is averaged with a circular kernel (no sharp edges, as in
    the paper's chain); grass and soil keep a small importance ``ground_level``.
    """
    fine = fine or min(cell / 6, 0.1)       # fine enough for canopy edges, bounded for large fields
    mask = OrchardLayout.generate(field, seed).canopy(fine)
    k = disk(max(1, int(round(blur_radius / fine)))).astype(np.float32)
    smooth = cv2.filter2D(mask.values.astype(np.float32), -1, k / k.sum(), borderType=cv2.BORDER_CONSTANT)
    v = ground_level + (1 - ground_level) * smooth / max(float(smooth.max()), 1e-12)
    pm = PriorityMap(mask.grid, v.astype(float)).resampled(cell)
    return pm.scaled(255.0)


# Reflectances (B, G, R, RE, NIR): green canopy, inter-row grass, bare soil
CANOPY = np.array([0.035, 0.085, 0.045, 0.24, 0.46])
GRASS = np.array([0.05, 0.10, 0.09, 0.19, 0.27])     # dry inter-row grass, NDVI about 0.5
SOIL = np.array([0.08, 0.11, 0.14, 0.18, 0.22])
BANDS = ("B", "G", "R", "RE", "NIR")


def synth_orthomosaic(size: tuple[float, float] = (30.0, 40.0), pixel: float = 0.05, heading_deg: float = 0.0,
                      origin: tuple[float, float] = (44.590556, 7.491667), crs: str = "utm", seed: int = 0,
                      margin: float = 4.0) -> tuple[np.ndarray, np.ndarray, dict, OrchardLayout]:
    """A multispectral orthomosaic of a synthetic orchard, its canopy mask and where it lies.

    The field (``size`` m, rows along its long side at ``heading_deg`` clockwise from north) is a
    rotated rectangle inside a north-up raster; pixels outside it are nodata. Returns
    (bands (5, H, W) float32 with nodata -10000, canopy (H, W) uint8 with 255 outside, profile
    for rasterio, layout). ``crs`` is "utm" (the zone of the origin) or "EPSG:4326".
    """
    import pyproj
    from rasterio.transform import from_origin

    rng = np.random.default_rng(seed)
    layout = OrchardLayout.generate(Box(0.0, size[0], 0.0, size[1]), seed)
    utm = utm_crs(*origin)
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", utm, always_xy=True)
    e0, n0 = to_utm.transform(origin[1], origin[0])
    th = math.radians(heading_deg)
    # field (x, y) -> (east, north) offsets
    ex, nx_ = math.cos(th), -math.sin(th)
    ey, ny_ = math.sin(th), math.cos(th)
    corners = np.array([[0, 0], [size[0], 0], [0, size[1]], [size[0], size[1]]])
    ce = e0 + corners[:, 0] * ex + corners[:, 1] * ey
    cn = n0 + corners[:, 0] * nx_ + corners[:, 1] * ny_
    west, east = ce.min() - margin, ce.max() + margin
    south, north = cn.min() - margin, cn.max() + margin
    W, H = int(math.ceil((east - west) / pixel)), int(math.ceil((north - south) / pixel))
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    E = west + (cols + 0.5) * pixel - e0
    N = north - (rows + 0.5) * pixel - n0
    x = E * ex + N * nx_
    y = E * ey + N * ny_
    inside = (x >= 0) & (x <= size[0]) & (y >= 0) & (y <= size[1])
    canopy = _canopy_at(layout, x, y)
    # soil: bare strips along the tree line and random patches; shadows on the side away from the sun
    d_row = np.abs(((x - ROW_SPACING / 2) + ROW_SPACING / 2) % ROW_SPACING - ROW_SPACING / 2)
    patches = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 0.6 / pixel) > 0.5
    soil = (~canopy) & ((d_row < 1.25) | patches)
    shadow = (~canopy) & _canopy_at(layout, x - 0.35, y + 0.25)
    refl = np.where(canopy[None], CANOPY[:, None, None], np.where(soil[None], SOIL[:, None, None],
                                                                   GRASS[:, None, None]))
    refl = refl * np.where(shadow, 0.45, 1.0)[None]
    refl = refl * (1 + 0.08 * rng.standard_normal((5, H, W))) + 0.005 * rng.standard_normal((5, H, W))
    bands = np.where(inside[None], np.clip(refl, 0.001, 1.0), -10000.0).astype(np.float32)
    mask = np.where(inside, canopy.astype(np.uint8), 255).astype(np.uint8)
    transform = from_origin(west, north, pixel, pixel)
    profile = {"driver": "GTiff", "width": W, "height": H, "count": 5, "dtype": "float32", "crs": utm,
               "transform": transform, "nodata": -10000.0, "compress": "deflate"}
    if crs.upper() == "EPSG:4326":
        bands, mask, profile = _to_wgs84(bands, mask, profile)
    return bands, mask, profile, layout


def _canopy_at(layout: OrchardLayout, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Whether field points lie under a canopy disc (trees looked up on their row/column lattice)."""
    t = layout.trees
    row = np.round((t[:, 0] - ROW_SPACING / 2) / ROW_SPACING).astype(int)
    col = np.round((t[:, 1] - t[:, 1].min()) / TREE_SPACING).astype(int)
    nr, nc = row.max() + 1, col.max() + 1
    grid = np.full((nr + 2, nc + 2, 3), np.nan)
    grid[row + 1, col + 1] = t
    r = np.round((x - ROW_SPACING / 2) / ROW_SPACING).astype(int)
    c = np.round((y - t[:, 1].min()) / TREE_SPACING).astype(int)
    out = np.zeros(x.shape, bool)
    for dc in (-2, -1, 0, 1, 2):
        rr, cc = np.clip(r + 1, 0, nr + 1), np.clip(c + 1 + dc, 0, nc + 1)
        tx, ty, tr = grid[rr, cc, 0], grid[rr, cc, 1], grid[rr, cc, 2]
        with np.errstate(invalid="ignore"):
            out |= (x - tx) ** 2 + (y - ty) ** 2 <= tr ** 2
    return out


def _to_wgs84(bands: np.ndarray, mask: np.ndarray, profile: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    src_crs, t = profile["crs"], profile["transform"]
    W, H = profile["width"], profile["height"]
    left, top = t.c, t.f
    right, bottom = left + W * t.a, top + H * t.e
    dst_t, dw, dh = calculate_default_transform(src_crs, "EPSG:4326", W, H, left, bottom, right, top)
    out = np.full((5, dh, dw), -10000.0, np.float32)
    reproject(bands, out, src_transform=t, src_crs=src_crs, dst_transform=dst_t, dst_crs="EPSG:4326",
              src_nodata=-10000.0, dst_nodata=-10000.0, resampling=Resampling.nearest)
    m = np.full((dh, dw), 255, np.uint8)
    reproject(mask, m, src_transform=t, src_crs=src_crs, dst_transform=dst_t, dst_crs="EPSG:4326",
              src_nodata=255, dst_nodata=255, resampling=Resampling.nearest)
    return out, m, dict(profile, crs="EPSG:4326", transform=dst_t, width=dw, height=dh)


def rgb_orthophoto(bands: np.ndarray, profile: dict, alpha: bool = False) -> tuple[np.ndarray, dict]:
    """An 8-bit RGB(A) orthophoto of a synthetic orthomosaic, as OpenDroneMap writes them.

    Without ``alpha`` the outside of the survey is plain black (0, 0, 0) and the
    file has no nodata tag; with it, a fourth band is 255 inside and 0 outside.
    """
    inside = bands[0] != profile["nodata"]
    rgb = np.clip(bands[[2, 1, 0]] * (255 / 0.25), 1, 255).astype(np.uint8)
    rgb = np.where(inside[None], rgb, 0).astype(np.uint8)
    out = np.concatenate([rgb, np.where(inside, 255, 0).astype(np.uint8)[None]]) if alpha else rgb
    prof = dict(profile, count=out.shape[0], dtype="uint8", nodata=None, photometric="RGB")
    if alpha:
        prof["alpha"] = "YES"
    return out, prof
