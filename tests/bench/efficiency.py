"""Mission efficiency, measured fairly: the recommended planner against the best survey over the field.

    python tests/bench/efficiency.py                       # all fields, simulated (about 5 minutes)
    python tests/bench/efficiency.py uniform               # one field
    python tests/bench/efficiency.py --flights orchard     # flown through the in-memory autopilots

Fields: the synthetic orchard (ifac2022 field), a uniform field of the same size, an irregular
polygon (the orchard clipped to a trapezoid, zero outside), and a psi0 grid of 133 x 213 cells of
0.5 m (sigma 0.6, delta 10). Planners: the recommended settings (preset orchard: plan.planner =
"auto", gamma = "auto"), the seed's controller (gamma 5000), the published speed clip (speed_limit
= "clip"), and the surveys over the field (lanes along the rows, strips split between the drones)
and crosshatch at every spacing of compare's sweep (1 to 3.5 sigma). ``--flights`` flies the
recommended plan and every survey through the emulator's vehicle model (PX4's velocity response and
acceleration limit, the bridge's look-ahead) in virtual time. Prints one JSON object per run and a
summary object per field.
"""
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.compare import SURVEY_SPACINGS, with_planner  # noqa: E402
from mission.config import Mission, Psi0Config, load_mission  # noqa: E402
from mission.coverage.grid import Box, Grid  # noqa: E402
from mission.maps.orchard import synthetic_priority  # noqa: E402
from mission.maps.priority import PriorityMap  # noqa: E402
from mission.scenario import Scenario  # noqa: E402
from mission.sources import scenario_for  # noqa: E402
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


def with_source(m: Mission, source, tmp: Path) -> Mission:
    """The mission reading its field from files in ``tmp`` (a priority raster or a psi0 grid), as a user's would."""
    if source == "psi0":
        g = Grid(-3.0, -3.0, 0.5, 0.5, 133, 213)
        pm = synthetic_priority(FIELD, 0.5, 0)
        v = np.zeros(g.shape)
        v[6:6 + pm.grid.nx, 6:6 + pm.grid.ny] = pm.scaled(255.0).values[:127, :201]
        path = tmp / "psi0.npy"
        np.save(path, v)
        return m.model_copy(update={"importance": m.importance.model_copy(update={
            "source": "psi0", "psi0": Psi0Config(path=str(path), x=(g.x0 + 0.25, g.x0 + 0.25 + 0.5 * 132),
                                                 y=(g.y0 + 0.25, g.y0 + 0.25 + 0.5 * 212), cell=(0.5, 0.5))})})
    pm = source(m)
    path = tmp / f"priority_{id(source)}.npy"
    np.save(path, pm.values.T[::-1, :])          # image-like: row 0 at the far end of the field
    return m.model_copy(update={"importance": m.importance.model_copy(update={
        "source": "raster", "raster": str(path), "raster_cell": pm.grid.cx})})


def scenario(m: Mission) -> Scenario:
    sc = scenario_for(m)
    sc.plan_flight()
    return sc


def fly(sc: Scenario) -> dict:
    tr = Trace()
    simulate(sc, [tr])
    a = tr.arrays()
    return figures(a["t"], a["J"] / a["J"][0], a["p"]) | ({"plan": sc.plan.label} if sc.plan else {})


def figures(t: np.ndarray, J: np.ndarray, p: np.ndarray) -> dict:
    """t10, J(60/120/240 s) and the distance flown of a J(t) curve and its positions (T, N, 2)."""
    hit = np.flatnonzero(J <= 0.1)
    dist = float(np.nansum(np.hypot(*np.diff(p, axis=0).transpose(2, 0, 1))))
    at = {f"J_{k}s": round(float(J[np.argmin(np.abs(t - k))]), 4) for k in (60, 120, 240)}
    return {"t10": float(t[hit[0]]) if hit.size else None, **at, "distance_m": round(dist, 1)}


def variants(m: Mission) -> dict[str, Mission]:
    ctrl = m.controller
    aacc = with_planner(m, "aacc")
    return {"recommended (preset orchard)": m,
            "seed controller (gamma 5000)": aacc.model_copy(update={"controller": ctrl.model_copy(
                update={"gamma": 5000.0})}),
            "published clip (gamma auto)": aacc.model_copy(update={"controller": ctrl.model_copy(
                update={"speed_limit": "clip"})})}


def surveys(m: Mission) -> list[tuple[str, Mission]]:
    """(label, mission) of every fair survey of the field: lanes and crosshatch at each swept spacing."""
    return [(f"survey {pattern} {k * m.sensing.sigma:g} m",
             with_planner(m, "survey" if pattern == "lanes" else "crosshatch", k * m.sensing.sigma))
            for pattern in ("lanes", "crosshatch") for k in SURVEY_SPACINGS]


def runs(name: str, m: Mission) -> list[dict]:
    out = []
    for label, mm in [*variants(m).items(), *surveys(m)]:
        sc = scenario(mm)
        row = {"field": name, "planner": label, **fly(sc)}
        if sc.plan is not None and sc.plan.candidates:
            row["planning_s"] = round(sc.plan.wall_s, 2)
        out.append(row)
        print(json.dumps(out[-1]), flush=True)
    return out


def flights(name: str, m: Mission, tmp: Path) -> list[dict]:
    """The recommended plan and every survey flown through the in-memory autopilots (virtual time)."""
    import asyncio

    import looptime

    from fleet_bridge.flight import demo
    from fleet_bridge.rundir import read_timeseries
    from mission.config import FlightConfig

    out = []
    todo = [("recommended (preset orchard)", m), *surveys(m)]
    for i, (label, mm) in enumerate(todo):
        run = tmp / f"{name}_{i}"
        loop = looptime.new_event_loop(start=0.0)
        try:
            asyncio.set_event_loop(loop)
            loop.run_until_complete(demo(mm.fleet.n, run, "memory", mission=mm,
                                         settings=FlightConfig(end_fraction=0.1, time_limit=DURATION)))
        finally:
            loop.close()
        ts = read_timeseries(run)
        n = mm.fleet.n
        p = np.stack([np.stack([ts[f"x{k}"], ts[f"y{k}"]], 1) for k in range(1, n + 1)], 1)
        s = json.loads((run / "summary.json").read_text())
        out.append({"field": name, "mode": "flight", "planner": label, "plan": s.get("plan"),
                    **figures(ts["t"], ts["J"] / ts["J"][0], p)})
        print(json.dumps(out[-1]), flush=True)
    return out


def summary(rows: list[dict]) -> dict:
    def key(r):
        return r["t10"] if r["t10"] is not None else float("inf")
    surveys = [r for r in rows if r["planner"].startswith("survey")]
    best = min(surveys, key=key)
    rec = next(r for r in rows if r["planner"].startswith("recommended"))
    return {"field": rows[0]["field"], "mode": rows[0].get("mode", "simulate"), "summary": True,
            "best_survey": best["planner"], "best_survey_t10": best["t10"], "recommended_plan": rec.get("plan"),
            "recommended_t10": rec["t10"], "recommended_at_or_ahead": key(rec) <= key(best),
            "gain_pct": None if rec["t10"] is None or best["t10"] is None
            else round(100 * (best["t10"] - rec["t10"]) / best["t10"], 1)}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    todo = missions()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args or list(todo):
            base, source = todo[name]
            m = with_source(base, source, Path(tmp))
            rows = flights(name, m, Path(tmp)) if "--flights" in sys.argv else runs(name, m)
            print(json.dumps(summary(rows)), flush=True)
