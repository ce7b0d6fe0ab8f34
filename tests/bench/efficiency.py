"""Mission efficiency, measured fairly: every planner against the best survey over the field.

    python tests/bench/efficiency.py            # all fields (about 3 minutes)
    python tests/bench/efficiency.py uniform    # one field

Fields: the synthetic orchard (ifac2022 field), a uniform field of the same size, an irregular
polygon (the orchard clipped to a trapezoid, zero outside), and a psi0 grid of 133 x 213 cells of
0.5 m (sigma 0.6, delta 10). Planners: the recommended settings (preset orchard: gamma = "auto"),
the seed's controller (gamma 5000), the published speed clip (speed_limit = "clip"), and surveys
over the field (lanes along the rows, strips split between the drones) and crosshatch at every
spacing from 1 to 3.5 sigma. Prints one JSON object per run and a summary object per field.
"""
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.compare import SURVEY_SPACINGS  # noqa: E402
from mission.config import Mission, Psi0Config, load_mission  # noqa: E402
from mission.grid import Box, Grid  # noqa: E402
from mission.priority import PriorityMap  # noqa: E402
from mission.scenario import Scenario, build  # noqa: E402
from sim.orchard import synthetic_priority  # noqa: E402
from sim.simulator import Trace, simulate  # noqa: E402

DURATION = 300.0
FIELD = Box(0.0, 60.0, 0.0, 97.5)


def orchard_map(m: Mission) -> PriorityMap:
    return synthetic_priority(FIELD, m.virtual_field.ground_cell, 0)


def uniform_map(m: Mission) -> PriorityMap:
    c = m.virtual_field.ground_cell
    nx, ny = round((FIELD.x1 - FIELD.x0) / c), round((FIELD.y1 - FIELD.y0) / c)
    return PriorityMap(Grid(0.0, 0.0, c, c, nx, ny), np.full((nx, ny), 255.0))


def irregular_map(m: Mission) -> PriorityMap:
    """The orchard inside a trapezoid: 60 m wide at y = 0, 30 m at the far end; nothing outside."""
    pm = orchard_map(m)
    g = pm.grid
    xs, ys = g.x0 + (np.arange(g.nx) + 0.5) * g.cx, g.y0 + (np.arange(g.ny) + 0.5) * g.cy
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    inside = X <= 60.0 - 30.0 * Y / 97.5
    return dataclasses.replace(pm, values=np.where(inside, pm.values, 0.0))


def missions() -> dict[str, tuple[Mission, object]]:
    base = load_mission(preset="orchard", overrides={"run": {"duration": DURATION}})
    out: dict[str, tuple[Mission, object]] = {
        "orchard": (base, orchard_map), "uniform": (base, uniform_map), "irregular": (base, irregular_map)}
    # a ready psi0 grid: 133 x 213 cells of 0.5 m, the orchard's priority as importance
    psi_m = base.model_copy(update={"sensing": base.sensing.model_copy(update={"sigma": 0.6, "delta": 10.0})})
    out["psi0-133x213"] = (psi_m, "psi0")
    return out


def scenario(name: str, m: Mission, source) -> Scenario:
    if source == "psi0":
        g = Grid(-3.0, -3.0, 0.5, 0.5, 133, 213)
        pm = synthetic_priority(FIELD, 0.5, 0)
        v = np.zeros(g.shape)
        v[6:6 + pm.grid.nx, 6:6 + pm.grid.ny] = pm.scaled(255.0).values[:127, :201]
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "psi0.npy"
            np.save(path, v)
            mm = m.model_copy(update={"importance": m.importance.model_copy(update={
                "source": "psi0", "psi0": Psi0Config(path=str(path), x=(g.x0 + 0.25, g.x0 + 0.25 + 0.5 * 132),
                                                     y=(g.y0 + 0.25, g.y0 + 0.25 + 0.5 * 212), cell=(0.5, 0.5))})})
            from sim.sources import scenario_for
            return scenario_for(mm)
    return build(m, priority=source(m))


def fly(sc: Scenario) -> dict:
    tr = Trace()
    simulate(sc, [tr])
    a = tr.arrays()
    t, J = a["t"], a["J"] / a["J"][0]
    hit = np.flatnonzero(J <= 0.1)
    dist = float(np.nansum(np.hypot(*np.diff(a["p"], axis=0).transpose(2, 0, 1))))
    at = {f"J_{k}s": round(float(J[np.argmin(np.abs(t - k))]), 4) for k in (60, 120, 240)}
    return {"t10": float(t[hit[0]]) if hit.size else None, **at, "distance_m": round(dist, 1)}


def runs(name: str, m: Mission, source) -> list[dict]:
    out = []
    ctrl = m.controller
    variants = {"recommended (gamma auto)": m,
                "seed controller (gamma 5000)": m.model_copy(update={"controller": ctrl.model_copy(
                    update={"gamma": 5000.0})}),
                "published clip (gamma auto)": m.model_copy(update={"controller": ctrl.model_copy(
                    update={"speed_limit": "clip"})})}
    for label, mm in variants.items():
        out.append({"field": name, "planner": label, **fly(scenario(name, mm, source))})
        print(json.dumps(out[-1]), flush=True)
    for label, sc in surveys(name, m, source):
        out.append({"field": name, "planner": label, **fly(sc)})
        print(json.dumps(out[-1]), flush=True)
    return out


def surveys(name: str, m: Mission, source):
    """(label, scenario) of every fair survey of the field: lanes and crosshatch at each swept spacing."""
    for pattern in ("lanes", "crosshatch"):
        for k in SURVEY_SPACINGS:
            yield f"survey {pattern} {k * m.sensing.sigma:g} m", scenario(name, m, source).with_survey(
                pattern, k * m.sensing.sigma)


def summary(rows: list[dict]) -> dict:
    def key(r):
        return r["t10"] if r["t10"] is not None else float("inf")
    surveys = [r for r in rows if r["planner"].startswith("survey")]
    best = min(surveys, key=key)
    rec = next(r for r in rows if r["planner"].startswith("recommended"))
    return {"field": rows[0]["field"], "summary": True, "best_survey": best["planner"], "best_survey_t10": best["t10"],
            "recommended_t10": rec["t10"], "recommended_at_or_ahead": key(rec) <= key(best)}


if __name__ == "__main__":
    todo = missions()
    for name in sys.argv[1:] or list(todo):
        m, source = todo[name]
        print(json.dumps(summary(runs(name, m, source))), flush=True)
