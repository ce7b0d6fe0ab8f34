"""What the operator sees while a mission flies: the latest state, short histories, the event log.

One object fed either by the flight itself (``coverage``, ``update_vehicles``, ``update_peers``,
``psi``, ``event``) or by MQTT messages (``watch --web``), and
read by the web view and the terminal status line. Histories are bounded so a
long mission does not grow it.
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from .lifecycle import Phase

if TYPE_CHECKING:
    from mission.coverage.grid import Grid

PHASES = frozenset(p.value for p in Phase)

TRAIL_POINTS = 600          # per vehicle, one every TRAIL_EVERY_S
TRAIL_EVERY_S = 0.5
J_EVERY_S = 0.5
PSI_EVERY_S = 1.0
EVENTS_KEPT = 200


def _num(v: Any) -> float | None:
    """A finite float, or None (JSON has no NaN)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _phase(p: object) -> str:
    """A lifecycle phase, or "?" for anything else a sender may have put there."""
    return p if isinstance(p, str) and p in PHASES else "?"


def _slot(seen: list[str], name: str) -> int:
    """Where a source (a mission on MQTT, another bridge of a shared field) stands among those heard: its
    vehicles are numbered 100 x that + id. A new one goes last."""
    if name not in seen:
        seen.append(name)
    return seen.index(name)


class LiveState:
    def __init__(self, mission: str = "", field: tuple[float, float, float, float] | None = None,
                 sigma: float | None = None):
        self.mission = mission
        self.field = field                  # x0, x1, y0, y1 of the field, m
        self.sigma = sigma
        self.t: float | None = None
        self.J: float | None = None
        self.J0: float | None = None
        self.vehicles: dict[int, dict] = {}
        self.trails: dict[int, deque] = {}
        self.j_history: deque = deque(maxlen=4000)
        self.events: deque = deque(maxlen=EVENTS_KEPT)
        self.psi_image: np.ndarray | None = None      # uint8 [ix, iy], 0..255 of psi0's maximum
        self.psi_grid: tuple[float, float, float, float] | None = None   # x0, y0, cx, cy of psi_image
        self.version = 0
        self.finished: str | None = None              # the outcome, once the mission has ended
        self._last_trail: dict[int, float] = {}
        self._last_psi = -math.inf
        self._missions: list[str] = []        # fed from MQTT: each mission (or shared field's bridge) seen
        self._bridges: list[str] = []         # fed by a shared field's flight: each other bridge heard

    # -- fed by the flight ----------------------------------------------------------------------
    def coverage(self, t: float, J: float, J0: float) -> None:
        self.t, self.J, self.J0 = float(t), float(J), float(J0)
        if not self.j_history or t - self.j_history[-1][0] >= J_EVERY_S:
            self.j_history.append((round(float(t), 2), float(J) / float(J0) if J0 else 0.0))
        self.version += 1

    def update_vehicles(self, vehicles: list[dict]) -> None:
        now = time.monotonic()
        for i, v in enumerate(vehicles):
            self._vehicle(int(v.get("sysid") or i + 1), v, now)
        self.version += 1

    def update_peers(self, reports: list[dict]) -> None:
        """Other bridges' vehicles on a shared field (MissionManager.peer_reports): the k-th bridge heard has its
        vehicles numbered 100 k + id and named <bridge>:<id>, as watch --web numbers a shared field's."""
        now = time.monotonic()
        for r in reports:
            k = _slot(self._bridges, r["bridge"]) + 1
            self._vehicle(100 * k + int(r["sysid"]), r, now, f"{r['bridge']}:{r['sysid']}")
        self.version += 1

    def _vehicle(self, vid: int, v: dict, now: float, name: str | None = None) -> None:
        x, y = _num(v.get("x")), _num(v.get("y"))
        self.vehicles[vid] = {
            "id": vid, "name": name or str(vid), "x": x, "y": y, "lat": _num(v.get("lat")), "lon": _num(v.get("lon")),
            "alt": _num(v.get("alt_rel", v.get("alt"))), "mode": str(v.get("mode") or "?"),
            "armed": bool(v.get("armed")), "battery": _num(v.get("battery")),
            "active": bool(v.get("active", True)), "phase": _phase(v.get("phase")), "seen": now}
        if x is not None and y is not None and now - self._last_trail.get(vid, -math.inf) >= TRAIL_EVERY_S:
            self.trails.setdefault(vid, deque(maxlen=TRAIL_POINTS)).append((round(x, 2), round(y, 2)))
            self._last_trail[vid] = now

    def psi(self, t: float, grid: Grid, psi: np.ndarray, psi0_max: float) -> None:
        """The importance map, at most once a second of mission time (the page redraws it every 2 s)."""
        if t - self._last_psi < PSI_EVERY_S:
            return
        self._last_psi = t
        a = np.asarray(psi, float).reshape(grid.shape)
        self.psi_image = np.clip(np.round(255 * a / max(psi0_max, 1e-12)), 0, 255).astype(np.uint8)
        self.psi_grid = (grid.x0, grid.y0, grid.cx, grid.cy)
        self.version += 1

    def event(self, rec: dict) -> None:
        self.events.append({k: v for k, v in rec.items() if isinstance(v, str | int | float | bool | type(None))})
        if rec.get("event") == "end":
            self.finished = self.finished or "ended"
        self.version += 1

    # -- fed from MQTT (watch --web) ----------------------------------------------------------
    def mqtt(self, topic: str, payload: dict) -> None:
        """One message of the topic tree (fleet-bridge/v1/<mission>/...), already parsed."""
        parts = topic.split("/")
        if len(parts) < 4:
            return
        k = _slot(self._missions, parts[2])
        self.mission = " + ".join(self._missions)
        kind = parts[3]
        if kind == "coverage":
            t, J, frac = _num(payload.get("t")), _num(payload.get("J")), _num(payload.get("J_fraction"))
            if t is None or J is None or frac is None:
                return
            self.coverage(t, J, J / frac if frac > 0 else (self.J0 or 0.0))
        elif kind == "vehicles" and len(parts) >= 6 and parts[5] == "state":
            try:
                vid = int(parts[4])
            except ValueError:
                return
            # several bridges on one field (each its own <mission>.<bridge>) may all use ids 1-3: the first
            # mission's keep theirs, the k-th other's are shown as 100 k + id, named by mission
            self._vehicle(100 * k + vid, payload, time.monotonic(), f"{parts[2]}:{vid}" if k else None)
        elif kind == "psi":
            nx, ny = payload.get("nx"), payload.get("ny")
            data = payload.get("data")
            if not (isinstance(nx, int) and isinstance(ny, int) and isinstance(data, list) and len(data) == nx * ny):
                return
            self.psi_image = np.clip(np.asarray(data, float), 0, 255).astype(np.uint8).reshape(nx, ny)
            vals = [_num(payload.get(k)) for k in ("x0", "y0", "cx", "cy")]
            if all(v is not None for v in vals):
                self.psi_grid = tuple(vals)       # type: ignore[assignment]
        elif kind == "events":
            self.event(payload)
        elif kind == "status":
            self.finished = str(payload.get("state")) if payload.get("state") in ("done", "aborted") else None
        else:
            return
        self.version += 1

    # -- read by the web view and the status line ---------------------------------------------
    def snapshot(self) -> dict:
        now = time.monotonic()
        vehicles = []
        for vid in sorted(self.vehicles):
            v = dict(self.vehicles[vid])
            v["link_age_s"] = round(now - v.pop("seen"), 2)
            vehicles.append(v)
        extent = None
        if self.psi_grid is not None and self.psi_image is not None:
            x0, y0, cx, cy = self.psi_grid
            nx, ny = self.psi_image.shape
            extent = [x0, x0 + nx * cx, y0, y0 + ny * cy]
        return {"mission": self.mission, "t": self.t, "J": self.J, "J0": self.J0, "psi_extent": extent,
                "J_fraction": self.J / self.J0 if self.J is not None and self.J0 else None,
                "vehicles": vehicles, "field": self.field, "sigma": self.sigma, "finished": self.finished,
                "version": self.version}

    def history(self) -> dict:
        return {"J": list(self.j_history), "trails": {str(k): list(v) for k, v in self.trails.items()},
                "events": list(self.events)[-50:]}
