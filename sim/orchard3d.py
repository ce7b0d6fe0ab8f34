"""A 3-D orchard to photograph: the synthetic orchard's trees as canopy volumes over textured ground.

Each tree of the mission's orchard layout (mission/maps/orchard.py, the same
trees its priority map was drawn from) becomes a trunk and an ellipsoidal
canopy: semi-axes r, r (the layout's canopy radius) and a height that makes
the tree 2-3 m tall, as apple trees on a trellis are. The true surface is
the union of the canopies; `surface_samples` draws it as points with normals
for scoring a reconstruction (`mission/camera/reconstruction.py`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission.config import Mission
from mission.coverage.grid import Box
from mission.maps.orchard import OrchardLayout

TRUNK_RADIUS = 0.07
TRUNK_TOP = (0.55, 0.75)        # m: where the canopy starts
CANOPY_HALF_HEIGHT = (0.7, 1.05)  # m: trees 2.0-2.9 m tall


@dataclass(frozen=True)
class Orchard3D:
    """Trees as (T, 6) rows: x, y, canopy centre height, horizontal semi-axis, vertical semi-axis, trunk top."""

    field: Box
    trees: np.ndarray
    seed: int

    @classmethod
    def from_layout(cls, layout: OrchardLayout, seed: int = 0) -> Orchard3D:
        rng = np.random.default_rng(seed + 7919)
        n = len(layout.trees)
        top = rng.uniform(*TRUNK_TOP, n)
        c = rng.uniform(*CANOPY_HALF_HEIGHT, n)
        t = np.column_stack([layout.trees[:, 0], layout.trees[:, 1], top + c, layout.trees[:, 2], c, top])
        return cls(layout.field, t, seed)

    @classmethod
    def of_mission(cls, m: Mission) -> Orchard3D:
        """The orchard of a mission whose importance is the synthetic orchard (importance.source = "synthetic")."""
        return cls.from_layout(OrchardLayout.generate(m.field.box, m.importance.seed), m.importance.seed)

    def inside(self, p: np.ndarray, eps: float = 0.0) -> np.ndarray:
        """Whether points (P, 3) lie inside some canopy (shrunk by ``eps`` in the normalised radius)."""
        out = np.zeros(len(p), bool)
        for x, y, zc, a, c, _ in self.trees:
            q = ((p[:, 0] - x) / a) ** 2 + ((p[:, 1] - y) / a) ** 2 + ((p[:, 2] - zc) / c) ** 2
            out |= q < (1.0 - eps) ** 2
        return out

    def surface_samples(self, spacing: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Points (P, 3) on the canopies' outer surface about ``spacing`` apart, with outward normals (P, 3).

        Points inside a neighbouring canopy (where hedgerow trees merge) are not
        surface and are left out.
        """
        pts, nrm = [], []
        for x, y, zc, a, c, _ in self.trees:
            area = 4 * math.pi * ((a ** 3.2 + 2 * (a * c) ** 1.6) / 3) ** (1 / 1.6)   # Thomsen's formula
            k = max(32, int(area / spacing ** 2))
            i = np.arange(k) + 0.5
            u = 1 - 2 * i / k                               # Fibonacci sphere: cos(polar angle)
            phi = math.pi * (1 + 5 ** 0.5) * i
            s = np.sqrt(1 - u * u)
            d = np.column_stack([s * np.cos(phi), s * np.sin(phi), u])
            p = np.column_stack([x + a * d[:, 0], y + a * d[:, 1], zc + c * d[:, 2]])
            n = d / np.array([a, a, c])
            pts.append(p)
            nrm.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        p, n = np.concatenate(pts), np.concatenate(nrm)
        outer = ~self.inside(p, eps=1e-6) & (p[:, 2] > 0.05)
        return p[outer], n[outer]
