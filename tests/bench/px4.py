"""The same mission on the simulator, the emulator and the real PX4 SITL (SIH), side by side; and the
conformance session (tests/conformance.py) against PX4 and the emulator.

    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py            # the three-way mission (about 2 min)
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py setpoints  # the probe mission per setpoint mode
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py setpoints --runs 5 --mode trajectory  # their spread
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py setpoints --runs 3 --mode velocity --nominal centroid
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py orchard [velocity|trajectory|mission]  # (25 min)
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py conformance
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py soak --runs 20   # 20 small missions per backend
    FLEET_BRIDGE_PX4_SITL=PACKAGE python tests/bench/px4.py fence --runs 8   # PX4's spread at a geofence

Prints one JSON object per run (and, for conformance, the README's markdown table on stderr).
FLEET_BRIDGE_BENCH_KEEP=DIR keeps the setpoint and orchard modes' run directories in DIR.
"""
import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.bench import stdout_to_stderr  # noqa: E402
from fleet_bridge.flight import FlyRequest, demo, demo_px4, fly, start_homes  # noqa: E402
from fleet_bridge.px4_sitl import Px4Fleet, api_url  # noqa: E402
from fleet_bridge.rundir import RunRecorder, read_timeseries  # noqa: E402
from mission.camera.sensing import exposure  # noqa: E402
from mission.config import FlightConfig, load_mission  # noqa: E402
from mission.sources import scenario_for  # noqa: E402
from sim.emulator import EmulatedFleet  # noqa: E402
from sim.simulator import simulate  # noqa: E402
from tests import conformance  # noqa: E402
from tests.conftest import free_udp_base  # noqa: E402
from tests.groundtruth import truth_heights  # noqa: E402

FIELD = {"name": "bench-px4", "field": {"x": [0.0, 24.0], "y": [0.0, 24.0]},
         "fleet": {"start": [[4.0, 2.0], [8.0, 2.0], [12.0, 2.0]]}, "run": {"duration": 40.0}}
SECONDS = 40.0


def probe_mission(nominal: str = "zero", start: list | None = None):
    """The 40 s probe mission with the controller's nominal input (the seed's "zero", or "centroid"), its starts
    moved if given."""
    fleet = {**FIELD["fleet"], **({} if start is None else {"start": start})}
    return load_mission(preset="ifac2022", overrides={**FIELD, "fleet": fleet, "controller": {"nominal": nominal}})


def summary_row(kind: str, run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text())
    ts = read_timeseries(run)
    t, J = ts["t"] - ts["t"][0], ts["J"] / s["J0"]
    n = s["drones"]
    speed = np.hypot(*[np.stack([ts[f"v{a}{i}"] for i in range(1, n + 1)]) for a in "xy"])
    at = {f"J_{k}s": round(float(J[np.argmin(np.abs(t - k))]), 4) for k in (10, 20, 30, 40) if t[-1] >= k - 0.1}
    row = {"run": kind, **at, "J_final": round(s["J_final_fraction"], 4), "min_separation_m": s["min_separation"],
           "max_speed": round(s["max_speed"], 2), "mean_speed": round(float(np.nanmean(speed)), 2),
           "distance_m": round(s["distance_flown"], 1)}
    if "z1" in ts:       # flights: the height each vehicle reported, and how much of the time it observed
        z = np.stack([ts[f"z{i}"] for i in range(1, n + 1)])
        z_c = json.loads((run / "summary.json").read_text()).get("z_c", 10.0)
        row.update({"altitude_min_m": round(float(np.nanmin(z)), 2), "altitude_max_m": round(float(np.nanmax(z)), 2),
                    "within_0.5m": round(float(np.nanmean(np.abs(z - z_c) <= 0.5)), 3),
                    "within_1m": round(float(np.nanmean(np.abs(z - z_c) <= 1.0)), 3),
                    "exposure_share": round(float(np.nanmean(exposure(z, z_c, 1.0))), 3)})
    return row


def truth_row(run: Path, ev: list[dict], ts: dict, z_c: float) -> dict:
    """PX4 SIH's own ground truth (its ULog's vehicle_local_position_groundtruth): the height above the ground
    each vehicle took off from while the bridge covered with it (the run's events ``ev`` and timeseries
    ``ts``), against z_c."""
    start = next((e for e in ev if e["event"] == "coverage_start"), None)
    logs = sorted((run / "px4").glob("instance_*/log/*/*.ulg"))
    if start is None or not logs:
        return {}
    h = []
    for i, path in enumerate(logs, 1):
        t_log, above = truth_heights(path)
        covering = np.isfinite(ts[f"z{i}"])           # boot clocks of instances started together: within 0.1 s
        h.append(np.interp(start["vehicle_time"] + ts["t"][covering], t_log, above))
    a = np.concatenate(h)
    return {"truth_height_mean_m": round(float(a.mean()), 2),
            "within_0.5m_truth": round(float(np.mean(np.abs(a - z_c) <= 0.5)), 3)}


def orchard_row(kind: str, run: Path) -> dict:
    """The orchard flight against its plan: predicted and flown t10, J every minute, height, speed."""
    s = json.loads((run / "summary.json").read_text())
    ev = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    plan = next((e for e in ev if e["event"] == "plan"), {})
    ts = read_timeseries(run)
    t, J = ts["t"] - ts["t"][0], ts["J"] / s["J0"]
    row = summary_row(kind, run)
    for k in ("J_10s", "J_20s", "J_30s", "J_40s"):
        row.pop(k, None)
    row.update({f"J_{k}s": round(float(J[np.argmin(np.abs(t - k))]), 4) for k in (60, 120, 180, 240)
                if t[-1] >= k - 0.1})
    hit = np.flatnonzero(J <= 0.1)
    flown = float(t[hit[0]]) if hit.size else None
    lanes = next((e for e in ev if e["event"] == "lanes_flown"), None)       # plan.execution = "mission"
    row.update({"plan": plan.get("chosen"), "t10_predicted_s": plan.get("t_target_s"),
                "t10_flown_s": None if flown is None else round(flown, 1), "outcome": s.get("outcome"),
                **({"missions_flown_s": lanes["t"]} if lanes else {}), **truth_row(run, ev, ts, s.get("z_c", 10.0))})
    return row


async def orchard(package: str, modes: tuple[str, ...] = ("trajectory", "velocity")) -> list[dict]:
    """The orchard preset (300 s) on 3 PX4 SIH vehicles and on the emulator (2x), per setpoint mode."""
    m = load_mission(preset="orchard", overrides={"run": {"duration": 300.0}})
    return await per_mode(package, m, m.flight.model_copy(update={"end_fraction": 0.0}), 2.0, orchard_row, modes)


async def setpoint_modes(package: str, runs: int = 1, modes: tuple[str, ...] = ("trajectory", "velocity"),
                         nominal: str = "zero") -> list[dict]:
    """The probe mission with each setpoint mode, on the emulator (real time) and on PX4 SITL, ``runs`` times
    each; with more than one run, a row per mode and autopilot with the spread of J(40) (AACC on PX4 is
    chaotic: one flight of the same code gave J(40) 0.056, another 0.149). Flight k's emulator draws its
    estimators' errors afresh (EmulatedFleet seed k; the first is the default draw), as each PX4 flight does.
    ``nominal``: the controller's nominal input, the seed's ("zero") or the Voronoi centroid's."""
    m = probe_mission(nominal)
    rows = []
    for k in range(runs):
        rows += [{"flight": k + 1, "nominal": nominal, **r} for r in await per_mode(
            package, m, FlightConfig(end_fraction=0.0, time_limit=SECONDS), 1.0, summary_row, modes,
            f"flight{k + 1}" if runs > 1 else "", seed=k)]
    if runs > 1:
        rows += spread(rows)
    return rows


def spread(rows: list[dict]) -> list[dict]:
    """Per setpoint mode: J(40) and the closest approach over the flights of each autopilot, and the emulator's
    median J(40) against PX4's (the issue's goal: within 10 %)."""
    out = []
    for mode in dict.fromkeys(r["setpoint"] for r in rows):
        per = {}
        for who in ("emulator", "PX4"):
            mine = [r for r in rows if r["setpoint"] == mode and r["run"].startswith(who) and "J_40s" in r]
            j = np.array([r["J_40s"] for r in mine])
            per[who] = {"flights": len(mine), "J_40s": [float(x) for x in j],
                        "J_40s_median": float(np.median(j)) if j.size else None,
                        "J_40s_range": [float(j.min()), float(j.max())] if j.size else None,
                        "min_separation_m": min((r["min_separation_m"] for r in mine), default=None)}
        e, p = per["emulator"]["J_40s_median"], per["PX4"]["J_40s_median"]
        out.append({"setpoint": mode, "spread": per,
                    "emulator_median_vs_px4": None if not e or not p else round(e / p - 1.0, 3)})
    return out


async def per_mode(package: str, m, flight: FlightConfig, speed: float, row,
                   modes: tuple[str, ...] = ("trajectory", "velocity"), sub: str = "", seed: int = 0) -> list[dict]:
    """The mission with each setpoint mode, on the emulator at ``speed`` (its estimators' draw ``seed``) and on 3
    PX4 SITL vehicles (their run directories under ``sub``, if given)."""
    rows = []
    keep = os.environ.get("FLEET_BRIDGE_BENCH_KEEP")      # a directory: the run directories are kept there
    with tempfile.TemporaryDirectory() as scratch:
        tmp = keep or scratch
        for mode in modes:
            # "mission": the lane plan uploaded and flown by the autopilots (pymavlink), velocity setpoints after
            mm = m.model_copy(update={"plan": m.plan.model_copy(update={"execution": "mission"})}) \
                if mode == "mission" else m
            backend = "pymavlink" if mode == "mission" else "mavsdk"
            fs = flight.model_copy(update={"setpoint": "velocity" if mode == "mission" else mode})
            out = Path(tmp) / sub / mode
            await demo(3, out / "emu", backend, free_udp_base(3), speed_factor=speed, mission=mm, settings=fs,
                       fleet_options={"seed": seed})
            rows.append({"setpoint": mode, **row(f"emulator ({backend}, {speed:g}x)", out / "emu")})
            await demo_px4(3, out / "px4", package, backend, mission=mm, settings=fs)
            rows.append({"setpoint": mode, **row(f"PX4 SITL SIH ({backend})", out / "px4")})
    return rows


async def three_way(package: str) -> list[dict]:
    m = load_mission(preset="ifac2022", overrides=FIELD)
    flight = FlightConfig(end_fraction=0.0, time_limit=SECONDS)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        sc = scenario_for(m)
        with RunRecorder(out / "sim", sc) as rec:
            simulate(sc, [rec])
            rec.close(completed=True)
        rows.append(summary_row("simulator", out / "sim"))
        await demo(3, out / "emu", "mavsdk", free_udp_base(3), speed_factor=1.0, mission=m, settings=flight)
        rows.append(summary_row("emulator (MAVSDK)", out / "emu"))
        await demo_px4(3, out / "px4", package, "mavsdk", mission=m, settings=flight)
        rows.append(summary_row("PX4 SITL SIH (MAVSDK)", out / "px4"))
    return rows


async def conformance_run(package: str) -> dict:
    m = load_mission(preset="ifac2022", overrides=FIELD)
    home = start_homes(m)[0]
    base = free_udp_base(1)

    async def emulated():
        async with EmulatedFleet(1, base_port=base, homes=[home]):
            return await conformance.session(f"udpin://0.0.0.0:{base}")
    with tempfile.TemporaryDirectory() as tmp, Px4Fleet(package, [home], Path(tmp)):
        real, emu = await asyncio.gather(conformance.session(api_url(0)), emulated())
    rows = conformance.compare(emu, real)
    print(conformance.table(rows), file=sys.stderr)
    return {"bench": "conformance", "rows": rows}


async def fence_spread(package: str, runs: int) -> list[dict]:
    """The geofence session (tests/conformance.py) on a fresh PX4 SIH vehicle ``runs`` times, and once on the
    emulator: how far past the fence each stops, so that the conformance tolerance is PX4's own spread."""
    m = load_mission(preset="ifac2022", overrides=FIELD)
    home = start_homes(m)[0]
    rows = []
    for k in range(runs):
        with tempfile.TemporaryDirectory() as tmp, Px4Fleet(package, [home], Path(tmp)):
            r = await conformance.fence_session(api_url(0))
        rows.append({"bench": "px4-fence-run", "run": k, "autopilot": "px4",
                     **{key: r[key] for key in ("stopped_past_fence_m", "breach_mode")}})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    base = free_udp_base(1)
    async with EmulatedFleet(1, base_port=base, homes=[home]):
        e = await conformance.fence_session(f"udpin://0.0.0.0:{base}")
    past = [r["stopped_past_fence_m"] for r in rows]
    rows.append({"bench": "px4-fence", "runs": runs, "px4_min": min(past), "px4_median": float(np.median(past)),
                 "px4_max": max(past), "emulator": e["stopped_past_fence_m"]})
    return rows


def soak_row(backend: str, run: int, out: Path, fly_wall: float) -> dict:
    """One soak run from its events: who entered coverage, the tries each step took, the outcome, the waits."""
    ev = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    phases: dict[int, list[str]] = {}
    for e in ev:
        if e["event"] == "phase":
            phases.setdefault(e["vehicle"], []).append(e["phase"])
    s = json.loads((out / "summary.json").read_text())
    start = next((e["wall"] for e in ev if e["event"] == "coverage_start"), None)
    ready = max((e["wall"] for e in ev if e["event"] == "phase" and e["phase"] == "ready"), default=None)
    plan_s = sum(e.get("wall_s", 0.0) for e in ev if e["event"] == "plan")
    tries = Counter()
    for e in ev:
        if e["event"] == "retry":
            tries[e["step"]] += 1
    return {"backend": backend, "run": run, "outcome": s.get("outcome"),
            "in_coverage": sum("in_coverage" in p for p in phases.values()), "vehicles": s.get("drones"),
            "retries": dict(tries), "final_phases": {k: p[-1] for k, p in phases.items()},
            "fly_to_coverage_s": None if start is None else round(start - fly_wall - plan_s, 1),
            "ready_to_coverage_s": None if start is None or ready is None else round(start - ready, 1)}


async def soak(package: str, runs: int, backends: list[str]) -> list[dict]:
    """``runs`` small missions on 3 fresh PX4 SIH vehicles per backend, one after another: a row per run
    (and on stderr as each ends) and a summary per backend."""
    m = load_mission(preset="ifac2022", overrides=FIELD)
    flight = FlightConfig(end_fraction=0.0, time_limit=15.0)
    summaries, every = [], []
    for backend in backends:
        rows: list[dict] = []
        for k in range(runs):
            with tempfile.TemporaryDirectory() as tmp, Px4Fleet(package, start_homes(m), Path(tmp) / "px4"):
                wall = time.time()
                try:
                    await fly(FlyRequest(m, [api_url(i) for i in range(3)], Path(tmp) / "run", backend,
                                         settings=flight, accept_risk=True))
                except Exception as e:          # a refused preflight, a link that never came: counted
                    print(json.dumps({"backend": backend, "run": k, "error": repr(e)}), flush=True)
                    rows.append({"backend": backend, "run": k, "outcome": "error", "in_coverage": 0, "retries": {},
                                 "fly_to_coverage_s": None, "ready_to_coverage_s": None})
                    continue
                rows.append(soak_row(backend, k, Path(tmp) / "run", wall))
            print(json.dumps({"bench": "px4-soak-run", **rows[-1]}), flush=True)    # progress, on stderr
        every += [{"bench": "px4-soak-run", **r} for r in rows]
        waits = [r["fly_to_coverage_s"] for r in rows if r["fly_to_coverage_s"] is not None]
        ready = [r["ready_to_coverage_s"] for r in rows if r["ready_to_coverage_s"] is not None]
        retries: Counter = Counter()
        for r in rows:
            retries.update(r["retries"])
        summaries.append({"bench": "px4-soak", "backend": backend, "runs": runs,
                          "all_in_coverage": sum(r["in_coverage"] == 3 for r in rows),
                          "outcomes": dict(Counter(r["outcome"] for r in rows)), "retries": dict(retries),
                          "fly_to_coverage_s": {"median": float(np.median(waits)), "max": max(waits)} if waits else None,
                          "ready_to_coverage_s": {"median": float(np.median(ready)), "max": max(ready)} if ready
                          else None})
    return every + summaries


if __name__ == "__main__":
    package = os.environ.get("FLEET_BRIDGE_PX4_SITL")
    if not package:
        sys.exit("set FLEET_BRIDGE_PX4_SITL to a PX4 SITL tree or its .tar.gz")
    if sys.argv[1:2] in (["soak"], ["fence"]) or (sys.argv[1:2] == ["setpoints"] and len(sys.argv) > 2):
        ap = argparse.ArgumentParser(prog=f"px4.py {sys.argv[1]}")
        ap.add_argument("--runs", type=int, default={"soak": 20, "fence": 8}.get(sys.argv[1], 1))
        ap.add_argument("--backend", choices=("mavsdk", "pymavlink"), action="append")
        ap.add_argument("--mode", choices=("trajectory", "velocity"), action="append", help="setpoints: the modes")
        ap.add_argument("--nominal", choices=("zero", "centroid"), default="zero",
                        help="setpoints: the controller's nominal input (tests/bench/probe.py: the spread of each)")
        a = ap.parse_args(sys.argv[2:])
        with stdout_to_stderr():
            if sys.argv[1] == "setpoints":
                out = [{"bench": "px4-setpoints", **row} for row in asyncio.run(setpoint_modes(
                    package, a.runs, tuple(a.mode or ("trajectory", "velocity")), a.nominal))]
            else:
                out = asyncio.run(soak(package, a.runs, a.backend or ["mavsdk", "pymavlink"]) if sys.argv[1] == "soak"
                                  else fence_spread(package, a.runs))
        for row in out:
            print(json.dumps(row), flush=True)
        sys.exit(0)
    with stdout_to_stderr():
        if sys.argv[1:] == ["conformance"]:
            out = [asyncio.run(conformance_run(package))]
        elif sys.argv[1:2] == ["orchard"]:      # orchard [MODE ...]: the setpoint modes to fly (default both)
            out = [{"bench": "px4-orchard", **row} for row in asyncio.run(orchard(package, tuple(sys.argv[2:])
                                                                                   or ("trajectory", "velocity")))]
        elif sys.argv[1:] == ["setpoints"]:
            out = [{"bench": "px4-setpoints", **row} for row in asyncio.run(setpoint_modes(package))]
        else:
            out = [{"bench": "px4-three-way", **row} for row in asyncio.run(three_way(package))]
    for row in out:
        print(json.dumps(row), flush=True)
