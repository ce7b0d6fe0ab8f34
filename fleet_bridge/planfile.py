"""A flight plan made once and flown later: ``fleet-bridge plan`` writes it, ``fly --plan`` flies it.

plan.json holds the choice (its candidates' figures, as a run directory's plan.json does), the lane plan's
waypoints, and what it was made for: one hash per part of the mission and the vehicle model it was planned
with. ``read`` refuses a plan whose parts differ from the mission at hand and names them, so a plan made
for another field, fleet, sensing or setpoint mode is never flown. Each vehicle's lanes are also written as
a QGroundControl .plan file, to look at, edit or fly from QGC.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from mission.config import FlightConfig
from mission.errors import InputError
from mission.frames import FieldFrame
from mission.plans.planner import AACC_DRAWS, Choice
from mission.plans.survey import LanePlan
from mission.scenario import Scenario
from mission.vehicle.response import (
    ACC_HOR,
    ACC_TILT,
    OBSERVE_S,
    OVERSHOOT,
    TAU,
    TAU_VELOCITY,
    VEL_FF,
    VEL_TI,
    XY_VEL_MAX,
)

from .lane_mission import lane_items

VERSION = 1
MAX_BYTES = 20_000_000
PATTERNS = ("lanes", "crosshatch")
AREAS = ("field", "importance")


def fingerprint(sc: Scenario, flight: FlightConfig) -> dict[str, str]:
    """One short hash per part of what the plan depends on."""
    m = sc.mission
    fb = sc.flight_box
    parts = {
        "field": [m.field.model_dump(mode="json"), [fb.x0, fb.x1, fb.y0, fb.y1], list(sc.grid.shape)],
        "importance": hashlib.sha256(np.ascontiguousarray(sc.state.psi0, dtype=float).tobytes()).hexdigest(),
        "fleet": m.fleet.model_dump(mode="json"),
        "sensing": [m.sensing.model_dump(mode="json"), m.virtual_field.model_dump(mode="json"), m.run.dt],
        "controller": [m.controller.model_dump(mode="json"), m.plan.model_dump(mode="json"), m.run.duration],
        "vehicle model": {"setpoint": flight.setpoint, "lookahead": flight.lookahead,
                          "margin": flight.collision_margin, "brake": flight.brake_decel,
                          "correction": flight.velocity_correction,
                          # lanes flown through PX4's velocity loop inverted, its integral observed
                          "response": [TAU, TAU_VELOCITY, VEL_FF, VEL_TI, ACC_HOR, ACC_TILT, XY_VEL_MAX, OBSERVE_S,
                                       OVERSHOOT, "lanes inverted"], "aacc draws": AACC_DRAWS},
    }
    return {k: hashlib.sha256(json.dumps(v, sort_keys=True).encode()).hexdigest()[:16] for k, v in parts.items()}


def write(path: Path, choice: Choice, sc: Scenario, flight: FlightConfig) -> None:
    lp = choice.plan
    doc = {"version": VERSION, "mission": sc.mission.name, "made_for": fingerprint(sc, flight), **choice.summary(),
           "plan": None if lp is None else {"pattern": lp.pattern, "spacing": lp.spacing, "then": lp.then,
                                            "edges": lp.edges, "area": lp.area,
                                            "paths": [np.asarray(w).round(4).tolist() for w in lp.paths]}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))


def read(path: Path, sc: Scenario, flight: FlightConfig) -> Choice:
    """The plan in ``path``, checked against this mission; InputError naming the file and what is wrong."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise InputError(f"--plan {path}: over {MAX_BYTES // 1_000_000} MB, not a plan file")
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"--plan {path}: not a readable plan file: {e}") from None
    if not isinstance(doc, dict) or doc.get("version") != VERSION or not isinstance(doc.get("made_for"), dict):
        raise InputError(f"--plan {path}: not a plan file of this version (make one with: fleet-bridge plan "
                         "MISSION --out DIR)")
    now = fingerprint(sc, flight)
    changed = [k for k in now if doc["made_for"].get(k) != now[k]]
    if changed:
        raise InputError(f"--plan {path}: made for another mission: {', '.join(changed)} changed since "
                         "(plan again: fleet-bridge plan MISSION --out DIR)")
    t = doc.get("t_target_s")
    t_target = float(t) if isinstance(t, int | float) and math.isfinite(t) else None
    cands = [c for c in doc.get("candidates") or [] if isinstance(c, dict)] \
        if isinstance(doc.get("candidates"), list) else []
    return Choice(str(doc.get("chosen", "aacc")), _lane_plan(path, doc.get("plan"), sc.mission.fleet.n), t_target,
                  cands, 0.0)


def _lane_plan(path: Path, p: Any, n: int) -> LanePlan | None:
    if p is None:
        return None
    try:
        paths = [np.asarray(w, dtype=float).reshape(-1, 2) for w in p["paths"]]
        ok = p["pattern"] in PATTERNS and p["then"] in ("aacc", "hold") and len(paths) == n \
            and all(np.all(np.isfinite(w)) for w in paths) and math.isfinite(float(p["spacing"])) \
            and isinstance(p.get("edges", False), bool) and p.get("area", "field") in AREAS
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"--plan {path}: its lane plan is malformed (pattern, spacing, then, edges, area, "
                         f"{n} paths of finite x, y waypoints)")
    return LanePlan(p["pattern"], float(p["spacing"]), paths, p["then"], p.get("edges", False),
                    p.get("area", "field"))


def qgc_plans(out: Path, lp: LanePlan, sc: Scenario, speed: float) -> list[Path]:
    """Each vehicle's lanes as a QGroundControl .plan (take-off, speed, waypoints at z_c relative to home,
    the camera triggered by distance when the mission sets one); the field box is its geofence."""
    m = sc.mission
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    box = sc.flight_box
    fence = [list(frame.to_geodetic(x, y, 0.0)[:2]) for x, y in
             ((box.x0, box.y0), (box.x1, box.y0), (box.x1, box.y1), (box.x0, box.y1))]
    trigger = m.camera.distance_m if m.camera is not None and m.camera.distance_m else None
    written = []
    for i, (way, start) in enumerate(zip(lp.paths, m.fleet.start)):
        home = frame.to_geodetic(float(start[0]), float(start[1]), 0.0)
        steps: list[tuple[int, list[float | None]]] = [(22, [0, 0, 0, None, home[0], home[1], m.fleet.z_c])]
        if trigger:
            steps.append((206, [trigger, 0, 1, 0, 0, 0, 0]))                                  # camera by distance
        # the speed and the waypoints, as plan.execution = "mission" uploads them
        steps += [(it.command, [None if math.isnan(v) else v for v in (*it.params, it.lat, it.lon, it.alt)])
                  for it in lane_items(way, frame, m.fleet.z_c, speed)]
        if trigger:
            steps.append((206, [0, 0, 0, 0, 0, 0, 0]))
        items = [{"type": "SimpleItem", "command": cmd, "frame": 3, "autoContinue": True, "doJumpId": k + 1,
                  "params": params, "AMSLAltAboveTerrain": None, "Altitude": m.fleet.z_c, "AltitudeMode": 1}
                 for k, (cmd, params) in enumerate(steps)]
        doc = {"fileType": "Plan", "version": 1, "groundStation": "fleet-bridge",
               "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": speed,
                           "hoverSpeed": speed, "plannedHomePosition": [home[0], home[1], home[2]], "items": items},
               "geoFence": {"version": 2, "circles": [],
                            "polygons": [{"version": 1, "inclusion": True, "polygon": fence}]},
               "rallyPoints": {"version": 2, "points": []}}
        path = out / f"vehicle_{i + 1}.plan"
        path.write_text(json.dumps(doc, indent=1))
        written.append(path)
    return written
