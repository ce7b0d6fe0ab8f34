"""How good a 3-D reconstruction of the canopy is, scored against the true surface.

The true surface is given as dense samples with outward normals. A
reconstructed point is a canopy point when it lies within ``CANOPY_BAND`` of
the nearest sample; its error is its distance to that sample's tangent plane
(second-order exact for samples a few centimetres apart). Completeness is the
share of surface samples with a canopy point within ``radius``:

- the top: samples whose normal is within 45 deg of straight up;
- the sides: samples whose normal is within 45 deg of horizontal, in 8 azimuth
  sectors of 45 deg (sector k faces 45k deg counter-clockwise from field +x, so
  sector 2 faces +y), which is where
  angle diversity should show;
- downward-facing samples (under the canopy) are not scored.

Only samples within ``region`` count, so that a flight over
part of a field is scored on that part.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from mission.coverage.grid import Box

SECTORS = 8
CANOPY_BAND = 0.3      # m: a point this close to the canopy surface is a canopy point
TOP_NZ = math.cos(math.radians(45.0))


def triangulation_angles(points: np.ndarray, tracks: list[np.ndarray]) -> np.ndarray:
    """Per point (P, 3), the largest angle (deg) between its rays to the camera centres of its track."""
    out = np.zeros(len(points))
    for i, cams in enumerate(tracks):
        if len(cams) < 2:
            continue
        ray = cams - points[i]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        out[i] = math.degrees(math.acos(float(np.clip((ray @ ray.T).min(), -1.0, 1.0))))
    return out


def score(points: np.ndarray, track_lengths: np.ndarray, tri_deg: np.ndarray, samples: np.ndarray,
          normals: np.ndarray, images: int, registered: int, radius: float = 0.1,
          region: Box | None = None) -> dict:
    """reconstruction.json's scores (see the module doc) and per-sample recovery for the figure."""
    if region is not None:
        keep = region.contains(samples)
        samples, normals = samples[keep], normals[keep]
    canopy = np.zeros(len(points), bool)
    err = np.zeros(0)
    if len(points) and len(samples):
        d, k = cKDTree(samples).query(points, distance_upper_bound=CANOPY_BAND)
        canopy = np.isfinite(d)
        kk = k[canopy]
        err = np.abs(np.einsum("pk,pk->p", points[canopy] - samples[kk], normals[kk]))
    near = np.zeros(len(samples), bool)
    if canopy.any() and len(samples):
        d2, _ = cKDTree(points[canopy]).query(samples, distance_upper_bound=radius)
        near = np.isfinite(d2)
    nz = normals[:, 2]
    top = nz >= TOP_NZ
    side = np.abs(nz) < TOP_NZ
    az = np.arctan2(normals[:, 1], normals[:, 0])
    width = 2 * math.pi / SECTORS
    sector = np.floor(((az + width / 2) % (2 * math.pi)) / width).astype(int) % SECTORS
    share = (lambda m: float(near[m].mean()) if m.any() else 0.0)
    return {
        "images": int(images),
        "images_registered_share": float(registered / images) if images else 0.0,
        "points": int(len(points)),
        "canopy_points": int(canopy.sum()),
        "accuracy_median_m": float(np.median(err)) if len(err) else None,
        "completeness_top": share(top),
        "completeness_sides": [share(side & (sector == s)) for s in range(SECTORS)],
        "completeness_sides_mean": share(side),
        "track_length_mean": float(np.mean(track_lengths[canopy])) if canopy.any() else 0.0,
        "triangulation_angle_median_deg": float(np.median(tri_deg[canopy])) if canopy.any() else 0.0,
        "radius_m": radius,
        "samples": {"top": int(top.sum()), "sides": int(side.sum())},
        "per_sample": {"xyz": samples, "recovered": near, "top": top, "side": side},
    }
