"""`fleet-bridge compare`: planners on the same field, J(t) on one figure and a table."""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mission.scenario import Scenario

import csv
import json
from pathlib import Path

import numpy as np

from mission.config import Mission
from mission.errors import InputError
from mission.sources import scenario_for
from sim.simulator import simulate

from .rundir import RunRecorder, read_timeseries

SURVEY_SPACINGS = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5)     # x sigma: the sweep a fair comparison makes
SURVEYS = ("survey", "crosshatch")
PHOTO_COLUMNS = ("views_median", "views_p10", "azimuth_sectors_median", "share_ge3_sectors",
                 "max_triangulation_deg_median")       # from the photos (when the mission has a camera)


def with_planner(m: Mission, planner: str, spacing: float | None = None) -> Mission:
    """The mission with plan.planner (and a survey's plan.spacing) set."""
    return m.model_copy(update={"plan": m.plan.model_copy(update={"planner": planner, "spacing": spacing})})


def planner_scenario(m: Mission, planner: str, priority: str | Path | None = None,
                     spacing: float | None = None) -> Scenario:
    """The mission's scenario, flown as planned (auto), by the coverage controller alone or by a survey."""
    if planner in SURVEYS and spacing is None:
        raise InputError(f"a {planner} needs a lane spacing")
    sc = scenario_for(with_planner(m, planner, spacing), priority)
    sc.plan_flight()
    return sc


def runs_for(m: Mission, planners: list[str]) -> list[tuple[str, Mission, str, float | None]]:
    """(label, mission, planner, lane spacing) for every run the comparison makes."""
    out: list[tuple[str, Mission, str, float | None]] = []
    for p in planners:
        if p == "auto":
            out.append(("auto (planned)", with_planner(m, "auto"), "auto", None))
        elif p == "aacc":
            m = with_planner(m, "aacc")
            out.append((f"aacc gamma={m.controller.gamma}", m, "aacc", None))
            if m.controller.gamma != "auto":
                auto = m.model_copy(update={"controller": m.controller.model_copy(update={"gamma": "auto"})})
                out.append(("aacc gamma=auto", auto, "aacc", None))
        elif p in SURVEYS:
            for k in SURVEY_SPACINGS:
                out.append((f"{p} lanes {k * m.sensing.sigma:g} m", m, p, k * m.sensing.sigma))
        else:
            raise InputError(f"--planners: unknown planner {p!r}; allowed auto, aacc, survey, crosshatch")
    return out


def _mark_best(rows: list[dict]) -> None:
    """Flag the fastest survey (time to 10 % of J0, then J at the end) of each pattern: the fair baseline."""
    for kind in SURVEYS:
        mine = [r for r in rows if r["planner"].startswith(kind + " ")]
        if mine:
            best = min(mine, key=lambda r: (r["t_10pct"] if r["t_10pct"] is not None else float("inf"),
                                            r["J_final"]))
            best["best_of_sweep"] = True


def compare(m: Mission, planners: list[str], out: str | Path, priority: str | Path | None = None,
            progress: bool = False) -> list[dict]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    curves = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (label, mm, planner, spacing) in enumerate(runs_for(m, planners)):
        sc = planner_scenario(mm, planner, priority, spacing)
        if planner == "auto" and sc.plan is not None:
            label = f"auto (plan: {sc.plan.label})"
        run_dir = out / f"run{i}_{planner}"
        with RunRecorder(run_dir, sc) as rec:
            simulate(sc, [rec], progress=progress)
            s = rec.close(completed=True, planner=label)
        ts = read_timeseries(run_dir)
        t, J = ts["t"], ts["J"] / ts["J"][0]
        at = {f"J_{k}s": (float(J[np.argmin(np.abs(t - k))]) if t[-1] >= k else None) for k in (60, 120, 240)}
        cq = s.get("coverage_quality", {})
        rows.append({"planner": label, **at, "t_10pct": s["t_10pct"], "t_1pct": s["t_1pct"],
                     "J_final": round(s["J_final_fraction"], 4), "distance_m": round(s["distance_flown"], 1),
                     **{k: cq.get(k) for k in PHOTO_COLUMNS},
                     "run": run_dir.name, "best_of_sweep": False})
        curves.append((label, planner, t, J))
    _mark_best(rows)
    for (label, planner, t, J), r in zip(curves, rows):
        if planner in ("auto", "aacc") or r["best_of_sweep"]:
            ax.plot(t, J, label=label + (" (best)" if r["best_of_sweep"] else ""),
                    lw=1.4 if planner in ("auto", "aacc") else 1.0, ls="--" if r["best_of_sweep"] else "-")
        else:
            ax.plot(t, J, lw=0.5, color="0.7", ls=":")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J / J0")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{m.name}: {m.fleet.n} drones")
    fig.tight_layout()
    fig.savefig(out / "compare.png", dpi=120)
    plt.close(fig)
    (out / "compare.json").write_text(json.dumps(rows, indent=2))
    with open(out / "compare.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return rows


def table(rows: list[dict]) -> str:
    fmt = lambda v: "-" if v is None else (f"{v:.3f}" if isinstance(v, float) and v < 10 else f"{v:g}")
    head = ("| planner | J(60 s) | J(120 s) | J(240 s) | t 10 % | t 1 % | distance | views (median, p10) | "
            "sectors | >= 3 sectors | triangulation |\n|---|---|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['planner']}{' **(best)**' if r.get('best_of_sweep') else ''} | {fmt(r['J_60s'])} | "
            f"{fmt(r['J_120s'])} | {fmt(r['J_240s'])} | {fmt(r['t_10pct'])} | "
            f"{fmt(r['t_1pct'])} | {r['distance_m']:g} m | {fmt(r.get('views_median'))}, {fmt(r.get('views_p10'))} | "
            f"{fmt(r.get('azimuth_sectors_median'))} | {fmt(r.get('share_ge3_sectors'))} | "
            f"{fmt(r.get('max_triangulation_deg_median'))} deg |" for r in rows]
    return "\n".join([head, *body])
