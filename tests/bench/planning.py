"""Planning before take-off: how long the user waits, and what is chosen, now and by the old method.

    python tests/bench/planning.py            # orchard, uniform and psi0 fields (about 2 minutes)
    python tests/bench/planning.py orchard

For each field the plan is made for ``simulate`` (single integrators) and for ``fly`` (PX4's response to
the mission's setpoints, trajectory and velocity, and the flight's look-ahead). ``method`` "compiled" is
the product's (a lane plan's flight by the response compiled, mission.vehicle.response.fly_lanes); "python" is the
method before it (PathFollower and the response stepped in Python), run on the same scenario in the same
process: the choices must be the same. Prints one JSON object per run.
"""
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.bench import stdout_to_stderr  # noqa: E402
from mission.plans.planner import choose  # noqa: E402
from mission.sources import scenario_for  # noqa: E402
from mission.vehicle.response import OffboardResponse  # noqa: E402
from tests.bench.efficiency import missions, with_source  # noqa: E402

FIELDS = ("orchard", "uniform", "psi0-133x213")


class Stepped:
    """An OffboardResponse that is not one: mission.plans.planner steps it in Python."""

    def __init__(self, r: OffboardResponse):
        self.r = r

    def __call__(self, v, u, dt):
        return self.r(v, u, dt)

    def reported(self, p, v, dt):
        return self.r.reported(p, v, dt)


def one(sc, model: str, method: str) -> dict:
    m = sc.mission
    if model == "simulate":
        dynamics, look = None, 0.0
    else:
        velocity = model == "fly-velocity"
        if method == "compiled":
            dynamics = lambda: OffboardResponse(m.fleet.n, velocity)
        else:                                 # the same response and wander, stepped in Python
            dynamics = lambda: Stepped(OffboardResponse(m.fleet.n, velocity))
        look = m.flight.lookahead
    t0 = time.perf_counter()
    ch = choose(sc, None, dynamics, look)
    return {"model": model, "method": method, "wall_s": round(time.perf_counter() - t0, 2), "chosen": ch.label,
            "t_target_s": None if ch.t_target is None else round(ch.t_target, 2), "candidates": len(ch.candidates)}


def main(fields) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (m, source) in missions().items():
            if name not in fields:
                continue
            sc = scenario_for(with_source(m, source, Path(tmp)))
            for model in ("simulate", "fly-trajectory", "fly-velocity"):
                methods = ("compiled",) if model == "simulate" else ("compiled", "python")
                res = [one(sc, model, meth) for meth in methods]
                same = len({r["chosen"] for r in res}) == 1
                rows += [{"bench": "planning", "field": name, **r, "same_choice": same} for r in res]
    return rows


if __name__ == "__main__":
    with stdout_to_stderr():
        rows = main(sys.argv[1:] or FIELDS)
    for r in rows:
        print(json.dumps(r), flush=True)
