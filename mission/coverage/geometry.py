"""Distances between drones: one place for the pairwise geometry the controller, checks and metrics share."""
from __future__ import annotations

import math

import numpy as np


def pairwise(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """diff[i, j] = p_i - p_j (N, N, 2) and dist[i, j] = |p_i - p_j| with inf on the diagonal."""
    p = np.asarray(p, dtype=float)
    diff = p[:, None, :] - p[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, math.inf)
    return diff, dist


def closest_pair(p: np.ndarray) -> tuple[int, int, float]:
    """The two closest drones (NaN rows left out) and their distance; (-1, -1, inf) for fewer than two."""
    if len(p) < 2:
        return -1, -1, math.inf
    dist = pairwise(p)[1]
    dist[~np.isfinite(dist)] = math.inf
    k = int(np.argmin(dist))
    i, j = divmod(k, len(p))
    d = float(dist[i, j])
    return (i, j, d) if math.isfinite(d) else (-1, -1, math.inf)


def inside_polygon(poly: np.ndarray, p: np.ndarray) -> bool:
    """Whether point p lies inside the simple polygon poly (K, 2), by the even-odd rule (boundary: either).

    A loop over the edges, not numpy: fences have a few vertices, and every emulated vehicle asks at every
    physics step (3 us here against 33 us vectorised)."""
    x, y = float(p[0]), float(p[1])
    inside = False
    pts = np.asarray(poly, dtype=float).tolist()
    xa, ya = pts[-1]
    for xb, yb in pts:
        if (ya > y) != (yb > y) and x < xa + (y - ya) * (xb - xa) / (yb - ya):
            inside = not inside
        xa, ya = xb, yb
    return inside
