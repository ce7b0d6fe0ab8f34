"""Photographs and what photogrammetry gets from them: views, viewing directions, triangulation angles.

A photo is a camera pose in the field frame (x, y, z up) with the vehicle's
compass yaw and the gimbal's pitch (-90 deg = nadir, the DJI convention that
geo.txt and EXIF use). The camera is a pinhole: a point is in a photo when its
direction lies within half the horizontal field of view across the track and
half the vertical one along it.

Coverage quality is an independent check of what J promises: for canopy sample
points (priority >= 128 at the target height) it counts the photos that see
each point, the azimuth sectors (8 of 45 deg) they see it from at an off-nadir
angle of at least 10 deg, and the largest angle between two of its viewing
rays (the triangulation angle; found by two farthest-direction passes, which
is the exact maximum for rays spread along a great circle and within a few
degrees of it otherwise).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from mission.config import CameraConfig
from mission.coverage.grid import Grid

SECTORS = 8
MIN_OFF_NADIR_DEG = 10.0
CANOPY_LEVEL = 128.0
MAX_POINTS = 20_000
CHUNK = 64


@dataclass
class Photos:
    """Photos as columns (one entry per photo), in capture order per vehicle."""

    vehicle: np.ndarray      # int
    index: np.ndarray        # int, per vehicle from 1
    t: np.ndarray            # s, mission time
    x: np.ndarray            # field frame, m
    y: np.ndarray
    z: np.ndarray
    yaw_deg: np.ndarray      # compass, clockwise from north
    pitch_deg: np.ndarray    # gimbal: -90 nadir, 0 horizon
    roll_deg: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def empty(cls) -> Photos:
        z = np.zeros(0)
        return cls(z.astype(int), z.astype(int), z, z, z, z, z, z, z)

    @classmethod
    def from_rows(cls, rows: list[tuple]) -> Photos:
        """(vehicle, index, t, x, y, z, yaw_deg, pitch_deg, roll_deg) tuples."""
        if not rows:
            return cls.empty()
        a = np.array(rows, dtype=float)
        return cls(a[:, 0].astype(int), a[:, 1].astype(int), *(a[:, k] for k in range(2, 9)))


def forward(yaw_deg: np.ndarray, heading_deg: float) -> np.ndarray:
    """Field-frame unit vectors (M, 2) of compass yaws, for a field whose +y has bearing ``heading_deg``."""
    a = np.radians(np.asarray(yaw_deg, float) - heading_deg)
    return np.stack([np.sin(a), np.cos(a)], axis=-1)


def compass(fx: np.ndarray, fy: np.ndarray, heading_deg: float) -> np.ndarray:
    """Compass yaw (0..360) of field-frame directions."""
    return (heading_deg + np.degrees(np.arctan2(fx, fy))) % 360.0


class VirtualCamera:
    """Triggers a simulated camera every ``interval_s`` (or ``distance_m``) while a drone holds z_c.

    Used where no camera reports captures: `simulate`, and flights whose vehicles
    have no camera component. The yaw is the direction of travel (what PX4 does
    with velocity-only setpoints), held while the drone hovers.
    """

    def __init__(self, cam: CameraConfig, n: int, heading_deg: float):
        self.cam, self.heading = cam, heading_deg
        self.last_t = np.full(n, -math.inf)
        self.last_p = np.full((n, 2), np.nan)
        self.yaw = np.zeros(n)
        self.count = np.zeros(n, dtype=int)
        self.rows: list[tuple] = []

    def update(self, t: float, p: np.ndarray, v: np.ndarray, z: np.ndarray, observing: np.ndarray,
               vehicles: list[int] | None = None) -> None:
        moving = np.hypot(v[:, 0], v[:, 1]) > 0.2
        yaw = compass(v[:, 0], v[:, 1], self.heading)
        self.yaw = np.where(moving, yaw, self.yaw)
        for i in np.flatnonzero(observing):
            if self.cam.distance_m is not None:
                d = np.hypot(*(p[i] - self.last_p[i]))
                due = not np.isfinite(d) or d >= self.cam.distance_m
            else:
                due = t - self.last_t[i] >= (self.cam.interval_s or math.inf) - 1e-9
            if due:
                self.last_t[i], self.last_p[i] = t, p[i]
                self.count[i] += 1
                vid = vehicles[i] if vehicles is not None else i + 1
                self.rows.append((vid, int(self.count[i]), t, float(p[i, 0]), float(p[i, 1]), float(z[i]),
                                  float(self.yaw[i]), self.cam.pitch_deg - 90.0, 0.0))


def canopy_points(grid: Grid, priority: np.ndarray, z: float, level: float = CANOPY_LEVEL,
                  max_points: int = MAX_POINTS) -> np.ndarray:
    """(P, 3) sample points: centres of cells with priority >= level (on the 0..255 scale of the map's own
    maximum, whatever its units) on a regular lattice of at most max_points."""
    pri = np.asarray(priority, float).reshape(grid.shape)
    top = float(pri.max()) if pri.size else 0.0
    pri = pri * (255.0 / top) if top > 0 else pri
    ix, iy = np.nonzero(pri >= level)
    stride = max(1, math.ceil(math.sqrt(len(ix) / max_points)))
    keep = (ix % stride == 0) & (iy % stride == 0)
    ix, iy = ix[keep], iy[keep]
    return np.stack([grid.xc[ix], grid.yc[iy], np.full(len(ix), float(z))], axis=1)


def _camera_axes(ph: Photos, heading_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optical axis, image-right and image-up unit vectors (M, 3) in the field frame."""
    f = forward(ph.yaw_deg, heading_deg)
    tilt = np.radians(ph.pitch_deg + 90.0)         # 0 at nadir, towards the front
    c, s = np.cos(tilt)[:, None], np.sin(tilt)[:, None]
    fwd = np.concatenate([f, np.zeros((len(f), 1))], axis=1)
    down = np.array([0.0, 0.0, -1.0])
    up_z = np.array([0.0, 0.0, 1.0])
    axis = c * down + s * fwd
    img_up = c * fwd + s * up_z
    right = np.concatenate([f[:, 1:2], -f[:, 0:1], np.zeros((len(f), 1))], axis=1)
    return axis, right, img_up


def cam_from_world(ph: Photos, heading_deg: float) -> np.ndarray:
    """(M, 3, 3) rotations from the field frame into each photo's camera (COLMAP's: x right, y down, z ahead)."""
    axis, right, up = _camera_axes(ph, heading_deg)
    return np.stack([right, -up, axis], axis=1)


def half_fov_tan(cam: CameraConfig) -> tuple[float, float]:
    """tan of half the horizontal and vertical fields of view: the image's half-extent at unit depth."""
    return math.tan(math.radians(cam.hfov_deg / 2)), math.tan(math.radians(cam.vfov_deg / 2))


def focal_px(cam: CameraConfig, size: tuple[int, int]) -> tuple[float, float]:
    """Focal lengths (fx, fy) in pixels of the camera's fields of view on a ``size`` = (w, h) image."""
    th, tv = half_fov_tan(cam)
    return size[0] / 2 / th, size[1] / 2 / tv


def _chunks(n: int) -> Iterator[slice]:
    for a in range(0, n, CHUNK):
        yield slice(a, min(n, a + CHUNK))


def coverage_quality(points: np.ndarray, ph: Photos, cam: CameraConfig, heading_deg: float) -> dict:
    """Per-point views, sectors and triangulation angle, and their summary (see the module doc)."""
    P = len(points)
    views = np.zeros(P, dtype=int)
    sectors = np.zeros(P, dtype=np.uint8)
    if P == 0 or len(ph) == 0:
        return _summary(points, views, sectors, np.zeros(P), len(ph))
    axis, right, up = _camera_axes(ph, heading_deg)
    cams = np.stack([ph.x, ph.y, ph.z], axis=1)
    th, tv = half_fov_tan(cam)
    cos_min = math.cos(math.radians(MIN_OFF_NADIR_DEG))
    rays_sum = np.zeros((P, 3))

    def visible(sl: slice) -> tuple[np.ndarray, np.ndarray]:
        d = points[None, :, :] - cams[sl, None, :]                  # (m, P, 3) camera -> point
        depth = np.einsum("mpk,mk->mp", d, axis[sl])
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (depth > 0) & (np.abs(np.einsum("mpk,mk->mp", d, right[sl]) / depth) <= th) \
                & (np.abs(np.einsum("mpk,mk->mp", d, up[sl]) / depth) <= tv)
        ray = -d / np.linalg.norm(d, axis=2, keepdims=True)          # point -> camera
        return ok, ray

    for sl in _chunks(len(ph)):
        ok, ray = visible(sl)
        views += ok.sum(axis=0)
        rays_sum += np.einsum("mp,mpk->pk", ok, ray)
        off = ray[..., 2] <= cos_min                                  # off-nadir >= 10 deg
        az = np.arctan2(ray[..., 1], ray[..., 0])
        sec = (np.floor((az + math.pi) / (2 * math.pi / SECTORS)).astype(int) % SECTORS).astype(np.uint8)
        bits = np.where(ok & off, np.left_shift(np.uint8(1), sec), 0).astype(np.uint8)
        sectors |= np.bitwise_or.reduce(bits, axis=0)
    # triangulation: the ray farthest from the mean direction, then the ray farthest from that one
    mean = rays_sum / np.maximum(np.linalg.norm(rays_sum, axis=1, keepdims=True), 1e-12)
    a = _farthest(points, cams, visible, mean, len(ph))
    b = _farthest(points, cams, visible, a, len(ph))
    tri = np.degrees(np.arccos(np.clip(np.einsum("pk,pk->p", a, b), -1.0, 1.0)))
    tri = np.where(views >= 2, tri, 0.0)
    return _summary(points, views, sectors, tri, len(ph))


def _farthest(points: np.ndarray, cams: np.ndarray, visible: Callable[[slice], tuple[np.ndarray, np.ndarray]],
              ref: np.ndarray, m: int) -> np.ndarray:
    """Per point, the visible ray with the smallest dot product with ``ref`` (P, 3)."""
    best = np.full(len(points), np.inf)
    out = ref.copy()
    for sl in _chunks(m):
        ok, ray = visible(sl)
        dots = np.where(ok, np.einsum("mpk,pk->mp", ray, ref), np.inf)
        k = np.argmin(dots, axis=0)
        d = dots[k, np.arange(len(points))]
        better = d < best
        best = np.where(better, d, best)
        out[better] = ray[k[better], np.flatnonzero(better)]
    return out


def _summary(points: np.ndarray, views: np.ndarray, sectors: np.ndarray, tri: np.ndarray, photos: int) -> dict:
    n_sec = np.unpackbits(sectors[:, None], axis=1).sum(axis=1) if len(sectors) else np.zeros(0, int)
    q = (lambda a, p: float(np.percentile(a, p)) if len(a) else 0.0)
    share = (lambda mask: float(mask.mean()) if len(mask) else 0.0)
    return {
        "points": len(points), "photos": photos,
        "views_median": q(views, 50), "views_p10": q(views, 10), "views_mean": share(views),
        "share_seen": share(views > 0),
        "azimuth_sectors_median": q(n_sec, 50), "share_ge3_sectors": share(n_sec >= 3),
        "max_triangulation_deg_median": q(tri, 50),
        "per_point": {"x": points[:, 0], "y": points[:, 1], "views": views, "sectors": n_sec, "triangulation": tri},
    }
