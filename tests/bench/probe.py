"""How chaotic the 40 s probe mission (tests/bench/px4.py setpoints) is, without an autopilot: the mission flown
in the planner's PX4 model (mission.vehicle.response.OffboardResponse, the flight's safety filter) over many draws
of the reported positions' wander, each as another PX4 flight would draw it, per nominal input of the controller;
and on single integrators with the starts moved by a few centimetres; with ``--memory N``, also N flights through
the in-memory emulated autopilots (the bridge's whole path, virtual time), fleet seed k for flight k.

    python tests/bench/probe.py                       # 40 draws each of the seed's and the centroid input (2 min)
    python tests/bench/probe.py --draws 200 --setpoint trajectory
    python tests/bench/probe.py --draws 1 --memory 20 # and 20 emulated flights of each (about 1 min per flight)

Prints one JSON object per nominal input and dynamics: J(10/20/30/40 s) over the draws (median, quartiles, range)
and how many draws end above 0.10 of J0 (#26's goal for PX4).
"""
import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mission.config import FlightConfig  # noqa: E402
from mission.plans.planner import fly_exactly  # noqa: E402
from mission.sources import scenario_for  # noqa: E402
from mission.vehicle.response import OffboardResponse  # noqa: E402
from tests.bench.px4 import FIELD, SECONDS, probe_mission, summary_row  # noqa: E402

AT = (10.0, 20.0, 30.0, 40.0)
GOAL = 0.10


def j_at(sc, flight: FlightConfig | None, dynamics) -> list[float]:
    """J / J0 at each of AT seconds (each a rollout to that time: fly_exactly gives J at its horizon)."""
    return [fly_exactly(sc, None, sc.state.psi.copy(), t, 0.0, dynamics, 0.0 if flight is None else flight.lookahead,
                        flight)[1] / sc.state.J0 for t in AT]


def flown(m, flight: FlightConfig, seed: int, out: Path) -> list[float]:
    """J / J0 at each of AT seconds of the mission flown through the in-memory autopilots (fleet ``seed``)."""
    import asyncio

    import looptime

    from fleet_bridge.flight import demo

    loop = looptime.new_event_loop(start=0.0)
    try:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(demo(m.fleet.n, out, "memory", mission=m, settings=flight,
                                     fleet_options={"seed": seed}))
    finally:
        loop.close()
    row = summary_row("memory", out)
    return [row[f"J_{t:g}s"] for t in AT]


def stats(name: str, rows: list[list[float]]) -> dict:
    a = np.asarray(rows)
    out: dict = {"run": name, "draws": len(rows)}
    for k, t in enumerate(AT):
        q = np.percentile(a[:, k], [0, 25, 50, 75, 100])
        out[f"J_{t:g}s"] = {"median": round(float(q[2]), 4), "quartiles": [round(float(q[1]), 4), round(float(q[3]), 4)],
                            "range": [round(float(q[0]), 4), round(float(q[4]), 4)]}
    out["above_goal"] = int(np.sum(a[:, -1] > GOAL))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--setpoint", choices=("velocity", "trajectory"), default="velocity")
    ap.add_argument("--starts-cm", type=float, default=5.0, help="the single integrators' start spread (std)")
    ap.add_argument("--memory", type=int, default=0, metavar="N", help="also N flights through emulated autopilots")
    args = ap.parse_args()
    if args.draws < 1 or args.memory < 0:
        ap.error("--draws must be at least 1, --memory at least 0")
    flight = FlightConfig(end_fraction=0.0, time_limit=SECONDS, setpoint=args.setpoint)
    rng = np.random.default_rng(1)
    for nominal in ("zero", "centroid"):
        sc = scenario_for(probe_mission(nominal))
        rows = [j_at(sc, flight, lambda d=d: OffboardResponse(3, args.setpoint == "velocity", seed=d))
                for d in range(args.draws)]
        print(json.dumps({"nominal": nominal, "setpoint": args.setpoint, **stats("PX4 model", rows)}), flush=True)
        base = np.asarray(FIELD["fleet"]["start"], dtype=float)
        rows = []
        for d in range(args.draws):
            start = base + (rng.normal(0.0, args.starts_cm / 100.0, base.shape) if d else 0.0)
            rows.append(j_at(scenario_for(probe_mission(nominal, start.tolist())), None, None))
        print(json.dumps({"nominal": nominal, "starts_cm": args.starts_cm, **stats("single integrators", rows)}),
              flush=True)
        if args.memory:
            with tempfile.TemporaryDirectory() as tmp:
                rows = [flown(probe_mission(nominal), flight, k, Path(tmp) / f"flight{k}") for k in range(args.memory)]
            print(json.dumps({"nominal": nominal, "setpoint": args.setpoint, **stats("emulated autopilots", rows)}),
                  flush=True)


if __name__ == "__main__":
    main()
