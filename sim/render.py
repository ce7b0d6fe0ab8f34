"""Photos of the 3-D orchard, ray cast on the CPU: what a flight's camera would have seen.

A compiled ray caster (numba, parallel over image rows) rather than a
rasteriser: the scene is a few hundred analytic shapes (ellipsoid canopies,
cylinder trunks, a ground plane), so each pixel's ray meets only the trees
binned in the ground cells under it. Surfaces carry a solid 3-D noise
texture, the same from every viewpoint, with detail down to a few
centimetres so that SIFT finds features on leaves, bark and grass. Lambert
shading under a fixed sun; no shadows (they would move with nothing here).

Camera convention (COLMAP's): x right, y down, z along the optical axis;
``cam_from_world`` maps field-frame points into it.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from sim.orchard3d import TRUNK_RADIUS, Orchard3D

SKY = (200.0, 215.0, 235.0)
SUN = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
BIN = 1.0          # m: the ground cells trees are binned in


@njit(cache=True, inline="always")
def _hash(ix: int, iy: int, iz: int, seed: int) -> float:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return float(h & 0xFFFF) / 65535.0


@njit(cache=True)
def _noise(x: float, y: float, z: float, seed: int) -> float:
    """Value noise in [0, 1]: a smooth interpolation of lattice hashes."""
    ix, iy, iz = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - ix, y - iy, z - iz
    ux, uy, uz = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy), fz * fz * (3 - 2 * fz)
    acc = 0.0
    for dx in range(2):
        wx = ux if dx else 1 - ux
        for dy in range(2):
            wy = uy if dy else 1 - uy
            for dz in range(2):
                wz = uz if dz else 1 - uz
                acc += wx * wy * wz * _hash(int(ix) + dx, int(iy) + dy, int(iz) + dz, seed)
    return acc


@njit(cache=True)
def _fbm(x: float, y: float, z: float, f0: float, octaves: int, seed: int) -> float:
    """Sum of noise octaves from ``f0`` cycles per metre, each twice as fine and half as strong."""
    s, w, tot, f = 0.0, 1.0, 0.0, f0
    for k in range(octaves):
        s += w * _noise(x * f, y * f, z * f, seed + k)
        tot += w
        w *= 0.55
        f *= 2.0
    return s / tot


@njit(cache=True, inline="always")
def _contrast(v: float, gain: float) -> float:
    """Noise around 0.5 stretched to [-1, 1]: leaves and gaps, not a haze."""
    return min(1.0, max(-1.0, (v - 0.5) * gain))


@njit(cache=True)
def _shade(kind: int, px: float, py: float, pz: float, nx: float, ny: float, nz: float,
           sun: np.ndarray, seed: int) -> tuple[float, float, float]:
    lam = 0.4 + 0.6 * max(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
    if kind == 1:                                   # canopy: leaf clusters and the gaps between them
        big = _contrast(_fbm(px, py, pz, 1.5, 2, seed + 11), 2.5)
        leaf = _contrast(_fbm(px, py, pz, 8.0, 3, seed + 23), 4.0)
        v = 0.6 + 0.35 * leaf + 0.1 * big
        r, g, b = (70.0 + 25 * big) * v, (125.0 + 20 * leaf) * v, (45.0 + 15 * big) * v
    elif kind == 2:                                 # trunk: bark
        v = 0.7 + 0.3 * _contrast(_fbm(px * 3, py * 3, pz * 0.6, 6.0, 3, seed + 31), 3.0)
        r, g, b = 95.0 * v, 70.0 * v, 50.0 * v
    else:                                           # ground: grass and soil patches with clods and tufts
        m = min(1.0, max(0.0, (_fbm(px, py, 0.0, 0.35, 2, seed + 41) - 0.42) * 5))
        v = 0.7 + 0.3 * _contrast(_fbm(px, py, 0.0, 6.0, 3, seed + 53), 3.5)
        r = ((1 - m) * 95.0 + m * 150.0) * v
        g = ((1 - m) * 140.0 + m * 120.0) * v
        b = ((1 - m) * 60.0 + m * 85.0) * v
    return min(255.0, r * lam), min(255.0, g * lam), min(255.0, b * lam)


@njit(cache=True, parallel=True)
def _cast(trees: np.ndarray, starts: np.ndarray, members: np.ndarray, x0: float, y0: float, nbx: int, nby: int,
          top: float, reach: float, centre: np.ndarray, world_from_cam: np.ndarray, fx: float, fy: float,
          cx: float, cy: float, out: np.ndarray, sun: np.ndarray, trunk_r: float, seed: int) -> None:
    h, w = out.shape[0], out.shape[1]
    ox, oy, oz = centre[0], centre[1], centre[2]
    for v in prange(h):
        for u in range(w):
            a = (u + 0.5 - cx) / fx
            b = (v + 0.5 - cy) / fy
            dx = world_from_cam[0, 0] * a + world_from_cam[0, 1] * b + world_from_cam[0, 2]
            dy = world_from_cam[1, 0] * a + world_from_cam[1, 1] * b + world_from_cam[1, 2]
            dz = world_from_cam[2, 0] * a + world_from_cam[2, 1] * b + world_from_cam[2, 2]
            nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx, dy, dz = dx / nrm, dy / nrm, dz / nrm
            best, kind, hit = 1e30, 0, -1
            if dz < -1e-9:
                best = -oz / dz                                   # the ground
            # the stretch of the ray between the tree tops and the ground, and the cells under it
            t0 = max(0.0, (oz - top) / -dz) if dz < -1e-9 else 0.0
            t1 = best if best < 1e29 else t0 + 60.0
            xa, xb = ox + dx * t0, ox + dx * t1
            ya, yb = oy + dy * t0, oy + dy * t1
            i0 = max(0, int(math.floor((min(xa, xb) - reach - x0) / BIN)))
            i1 = min(nbx - 1, int(math.floor((max(xa, xb) + reach - x0) / BIN)))
            j0 = max(0, int(math.floor((min(ya, yb) - reach - y0) / BIN)))
            j1 = min(nby - 1, int(math.floor((max(ya, yb) + reach - y0) / BIN)))
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    c = i * nby + j
                    for q in range(starts[c], starts[c + 1]):
                        k = members[q]
                        tx, ty, zc, ra, rc, tt = trees[k, 0], trees[k, 1], trees[k, 2], trees[k, 3], \
                            trees[k, 4], trees[k, 5]
                        # canopy ellipsoid, in the frame where it is the unit sphere
                        px, py, pz = (ox - tx) / ra, (oy - ty) / ra, (oz - zc) / rc
                        qx, qy, qz = dx / ra, dy / ra, dz / rc
                        A = qx * qx + qy * qy + qz * qz
                        B = px * qx + py * qy + pz * qz
                        C = px * px + py * py + pz * pz - 1.0
                        disc = B * B - A * C
                        if disc > 0:
                            t = (-B - math.sqrt(disc)) / A
                            if 0 < t < best:
                                best, kind, hit = t, 1, k
                        # trunk: a vertical cylinder from the ground to the canopy
                        ex, ey = ox - tx, oy - ty
                        A2 = dx * dx + dy * dy
                        if A2 > 1e-12:
                            B2 = ex * dx + ey * dy
                            C2 = ex * ex + ey * ey - trunk_r * trunk_r
                            d2 = B2 * B2 - A2 * C2
                            if d2 > 0:
                                t = (-B2 - math.sqrt(d2)) / A2
                                z = oz + dz * t
                                if 0 < t < best and 0 <= z <= tt:
                                    best, kind, hit = t, 2, k
            if best >= 1e29:
                out[v, u, 0], out[v, u, 1], out[v, u, 2] = SKY[0], SKY[1], SKY[2]
                continue
            hx, hy, hz = ox + dx * best, oy + dy * best, oz + dz * best
            if kind == 1:
                ra, rc = trees[hit, 3], trees[hit, 4]
                nx, ny, nz = (hx - trees[hit, 0]) / (ra * ra), (hy - trees[hit, 1]) / (ra * ra), \
                    (hz - trees[hit, 2]) / (rc * rc)
            elif kind == 2:
                nx, ny, nz = hx - trees[hit, 0], hy - trees[hit, 1], 0.0
            else:
                nx, ny, nz = 0.0, 0.0, 1.0
            nn = math.sqrt(nx * nx + ny * ny + nz * nz)
            r, g, bb = _shade(kind, hx, hy, hz, nx / nn, ny / nn, nz / nn, sun, seed)
            out[v, u, 0], out[v, u, 1], out[v, u, 2] = r, g, bb


class Renderer:
    """Renders photos of one orchard; trees are binned once, each photo is one compiled pass."""

    def __init__(self, orchard: Orchard3D):
        self.orchard = orchard
        t = orchard.trees
        self.top = float((t[:, 2] + t[:, 4]).max()) if len(t) else 0.0
        self.reach = float(t[:, 3].max()) if len(t) else 0.0
        f = orchard.field
        self.x0, self.y0 = f.x0 - 2 * BIN, f.y0 - 2 * BIN
        self.nbx = int(math.ceil((f.x1 - self.x0) / BIN)) + 3
        self.nby = int(math.ceil((f.y1 - self.y0) / BIN)) + 3
        cell = (np.clip(((t[:, 0] - self.x0) // BIN).astype(int), 0, self.nbx - 1) * self.nby
                + np.clip(((t[:, 1] - self.y0) // BIN).astype(int), 0, self.nby - 1))
        order = np.argsort(cell, kind="stable")
        self.members = order.astype(np.int64)
        counts = np.bincount(cell, minlength=self.nbx * self.nby)
        self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.trees = np.ascontiguousarray(t, dtype=np.float64)

    def render(self, cam_from_world: np.ndarray, centre: np.ndarray, size: tuple[int, int],
               focal: tuple[float, float]) -> np.ndarray:
        """An (H, W, 3) uint8 RGB photo from a camera at ``centre`` with rotation ``cam_from_world`` (3, 3)."""
        w, h = size
        out = np.empty((h, w, 3), np.float64)
        _cast(self.trees, self.starts, self.members, self.x0, self.y0, self.nbx, self.nby, self.top, self.reach,
              np.asarray(centre, np.float64), np.ascontiguousarray(np.asarray(cam_from_world, np.float64).T),
              float(focal[0]), float(focal[1]), w / 2.0, h / 2.0, out, SUN, TRUNK_RADIUS,
              int(self.orchard.seed))
        return np.clip(out, 0, 255).astype(np.uint8)
