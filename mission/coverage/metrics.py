"""Mission metrics, accumulated tick by tick so long flights need no history in memory."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mission.coverage.geometry import closest_pair


def min_separation(p: np.ndarray) -> float:
    """Smallest distance between two drones at positions p (N, 2), NaN rows left out; inf for one drone."""
    return closest_pair(p)[2]


class RunningSummary:
    """J0, final J, times to 10 % and 1 % of J0, max speed, min separation, distance flown."""

    FRACTIONS = (0.1, 0.01)

    def __init__(self, J0: float):
        self.J0 = J0
        self.J = J0
        self.t = 0.0
        self.reached: dict[float, float | None] = {f: None for f in self.FRACTIONS}
        self.max_speed = 0.0
        self.min_sep = math.inf
        self.distance = 0.0
        self.ticks = 0
        self._last_p: np.ndarray | None = None

    def tick(self, t: float, J: float, p: np.ndarray, v: np.ndarray) -> None:
        self.t, self.J = t, J
        self.ticks += 1
        for f, when in self.reached.items():
            if when is None and f * self.J0 >= J:
                self.reached[f] = t
        speed = np.hypot(v[:, 0], v[:, 1])
        if np.any(np.isfinite(speed)):
            self.max_speed = max(self.max_speed, float(np.nanmax(speed)))
        self.min_sep = min(self.min_sep, min_separation(p))
        if self._last_p is not None:
            self.distance += float(np.nansum(np.hypot(*(p - self._last_p).T)))
        self._last_p = p.copy()

    def resume_from(self, path: str | Path) -> None:
        """Carry a crashed run's summary (JSON) over, so the resumed summary covers the whole mission."""
        import json
        from pathlib import Path

        p = Path(path)
        if not p.exists():
            return
        old = json.loads(p.read_text())
        self.max_speed = old.get("max_speed") or 0.0
        self.min_sep = old.get("min_separation") or math.inf
        self.distance = old.get("distance_flown") or 0.0
        self.ticks = old.get("ticks") or 0
        self.reached = {0.1: old.get("t_10pct"), 0.01: old.get("t_1pct")}

    def as_dict(self) -> dict:
        return {
            "J0": self.J0,
            "J_final": self.J,
            "J_final_fraction": self.J / self.J0 if self.J0 > 0 else 0.0,
            "t_final": self.t,
            "t_10pct": self.reached[0.1],
            "t_1pct": self.reached[0.01],
            "max_speed": self.max_speed,
            "min_separation": None if math.isinf(self.min_sep) else self.min_sep,
            "distance_flown": self.distance,
            "ticks": self.ticks,
        }
