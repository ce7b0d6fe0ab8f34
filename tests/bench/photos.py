"""What the photos give photogrammetry, per planner, at equal flight time.

    python tests/bench/photos.py            # orchard and irregular fields (about 2 minutes); JSON lines
    python tests/bench/photos.py orchard

Every planner of tests/bench/efficiency.py (the recommended settings, the seed's controller,
lanes and crosshatch surveys at every spacing) flies the field for the same time: the time
the fastest survey needs to reach J <= 10 % J0 on that field. The mission's camera (ifac2022's
nadir 4:3 camera, one photo a second) is triggered virtually along each track; for the canopy
points (priority >= 128) the bench reports views, azimuth sectors and triangulation angle.
"""
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mission.photos import Photos, VirtualCamera, canopy_points, coverage_quality  # noqa: E402
from sim.simulator import Trace, simulate  # noqa: E402
from tests.bench.efficiency import missions, scenario, surveys  # noqa: E402


def fly(sc, duration: float) -> dict:
    m = sc.mission
    tr = Trace()
    simulate(sc, [tr], duration=duration)
    a = tr.arrays()
    cam = VirtualCamera(m.camera, m.fleet.n, m.field.heading_deg)
    z = np.full(m.fleet.n, m.fleet.z_c)
    for t, p, v in zip(a["t"], a["p"], a["v"]):
        cam.update(float(t), p, v, z, np.ones(m.fleet.n, bool))
    g = sc.vfield.ground
    pts = canopy_points(g, sc.vfield.phi0, m.virtual_field.target_z)
    q = coverage_quality(pts, Photos.from_rows(cam.rows), m.camera, m.field.heading_deg)
    q.pop("per_point")
    J = a["J"] / a["J"][0]
    return {"J_end": round(float(J[-1]), 4), **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in q.items()}}


def runs(name: str, m, source, t10: dict[str, float]) -> list[dict]:
    duration = t10[name]
    out = []
    variants = {"recommended (gamma auto)": m,
                "seed controller (gamma 5000)": m.model_copy(update={"controller": m.controller.model_copy(
                    update={"gamma": 5000.0})})}
    for label, mm in variants.items():
        out.append({"field": name, "planner": label, "flight_s": duration, **fly(scenario(name, mm, source), duration)})
        print(json.dumps(out[-1]), flush=True)
    for label, sc in surveys(name, m, source):
        out.append({"field": name, "planner": label, "flight_s": duration, **fly(sc, duration)})
        print(json.dumps(out[-1]), flush=True)
    return out


# the best survey's time to 10 % of J0 on each field (tests/bench/efficiency.py, README table)
BEST_SURVEY_T10 = {"orchard": 166.3, "irregular": 145.8}

if __name__ == "__main__":
    todo = missions()
    for name in sys.argv[1:] or list(BEST_SURVEY_T10):
        m, source = todo[name]
        runs(name, m, source, BEST_SURVEY_T10)
