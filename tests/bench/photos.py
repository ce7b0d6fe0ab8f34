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
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mission.camera.photos import Photos, VirtualCamera, canopy_points, coverage_quality  # noqa: E402
from sim.simulator import Trace, simulate  # noqa: E402
from tests.bench.efficiency import missions, scenario, surveys, variants, with_source  # noqa: E402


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


def runs(name: str, m, t10: dict[str, float]) -> list[dict]:
    duration = t10[name]
    out = []
    for label, mm in [*list(variants(m).items())[:2], *surveys(m)]:
        out.append({"field": name, "planner": label, "flight_s": duration, **fly(scenario(mm), duration)})
        print(json.dumps(out[-1]), flush=True)
    return out


# the best survey's time to 10 % of J0 on each field (tests/bench/efficiency.py, README table)
BEST_SURVEY_T10 = {"orchard": 166.3, "irregular": 145.8}

if __name__ == "__main__":
    todo = missions()
    with tempfile.TemporaryDirectory() as tmp:
        for name in sys.argv[1:] or list(BEST_SURVEY_T10):
            base, source = todo[name]
            runs(name, with_source(base, source, Path(tmp)), BEST_SURVEY_T10)
