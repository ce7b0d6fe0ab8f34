"""What COLMAP rebuilds of the canopy, per planner, at equal flight time and an equal number of photos.

    python tests/bench/reconstruction.py            # 11 minutes here; one JSON object
    python tests/bench/reconstruction.py --quick    # a 10 x 12 m orchard for 12 s: a few minutes
    python tests/bench/reconstruction.py --pitch 30 # the gimbal tilted 30 deg forward of nadir

`fleet-bridge compare` flies, in the simulator, the recommended settings (preset orchard: the
planner chooses), AACC alone (gamma = "auto") and the lane and crosshatch surveys at every
spacing over one synthetic orchard for the same time; the best survey and the best crosshatch
of those sweeps are kept, as a user would fly them. Every flight's photos are thinned evenly
to the smallest count among them, rendered from the 3-D orchard (sim/orchard3d.py) and
triangulated by COLMAP from the recorded poses. Each row holds the proxy
(coverage_quality.json: views, sectors, triangulation) next to the truth
(reconstruction.json: completeness of the canopy's top and sides).
"""
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.compare import compare  # noqa: E402
from fleet_bridge.images import COLUMNS, quality  # noqa: E402
from fleet_bridge.reconstruct import reconstruct  # noqa: E402
from fleet_bridge.render import render_run  # noqa: E402
from mission.config import load_mission  # noqa: E402

FULL = {"field": {"x": [0.0, 28.0], "y": [0.0, 36.0]}, "run": {"duration": 60.0}}
QUICK = {"field": {"x": [0.0, 10.0], "y": [0.0, 12.0]}, "fleet": {"start": [[2.0, 0.5], [5.0, 0.5]]},
         "run": {"duration": 12.0}}
WIDTH = 800
TIE = 0.005         # completeness this close is a tie: the same flight reconstructed twice differed by 1e-4
RADIUS = 0.1         # m: completeness counts a surface sample recovered with a point this close
PROXY = ("views_median", "azimuth_sectors_median", "share_ge3_sectors", "max_triangulation_deg_median")
TRUTH = ("images_registered_share", "canopy_points", "accuracy_median_m", "completeness_top", "completeness_sides",
         "track_length_mean", "triangulation_angle_median_deg")


def thin(run: Path, keep: int) -> None:
    """Keep ``keep`` of the run's photos, evenly spread over its images.csv (and geo.txt)."""
    lines = (run / "images.csv").read_text().splitlines()
    head, body = lines[0], lines[1:]
    assert head.split(",") == COLUMNS
    if len(body) > keep:
        step = len(body) / keep
        body = [body[int(i * step)] for i in range(keep)]
        (run / "images.csv").write_text("\n".join([head, *body]) + "\n")
        files = {line.rsplit(",", 1)[1] for line in body}
        geo = (run / "geo.txt").read_text().splitlines()
        (run / "geo.txt").write_text("\n".join([geo[0], *[g for g in geo[1:] if g.split()[0] in files]]) + "\n")


def main(quick: bool, pitch: float = 0.0) -> dict:
    m = load_mission(preset="orchard", overrides={"name": "bench-reconstruction", **(QUICK if quick else FULL),
                                                  "camera": {"pitch_deg": pitch}})
    tmp = Path(tempfile.mkdtemp(prefix="bench-recon-"))
    t0 = time.perf_counter()
    try:
        rows = compare(m, ["auto", "aacc", "survey", "crosshatch"], tmp / "compare")
        chosen = [r for r in rows if r["planner"].startswith(("auto", "aacc")) or r["best_of_sweep"]]
        runs = [tmp / "compare" / r["run"] for r in chosen]
        counts = [sum(1 for _ in open(d / "images.csv")) - 1 for d in runs]
        keep = min(counts)
        out = []
        for r, d, n in zip(chosen, runs, counts):
            thin(d, keep)
            cq = quality(d, figure=False)
            render_run(d, width=WIDTH, quiet=True)
            q = reconstruct(d, d / "reconstruction", radius=RADIUS)
            sides = q["completeness_sides"]
            out.append({"planner": r["planner"], "J_end": r["J_final"], "t10": r["t_10pct"],
                        "photos_taken": n, "photos": q["images"],
                        **{k: cq[k] for k in PROXY}, **{k: q[k] for k in TRUTH},
                        "completeness_sides_mean": sum(sides) / len(sides), "completeness_sides_min": min(sides)})
            print(json.dumps(out[-1]), file=sys.stderr, flush=True)
        rec = out[0]
        verdict = {o["planner"]: {"top": rec["completeness_top"] >= o["completeness_top"] - TIE,
                                  "sides": rec["completeness_sides_mean"] >= o["completeness_sides_mean"] - TIE}
                   for o in out[1:]}
        return {"bench": "reconstruction", "field_m": [m.field.x[1] - m.field.x[0], m.field.y[1] - m.field.y[0]],
                "drones": m.fleet.n, "flight_s": m.run.duration, "camera_pitch_deg": pitch, "render_width_px": WIDTH, "poses": "known",
                "radius_m": RADIUS, "rows": out, "recommended_at_least_as_good": verdict,
                "seconds": round(time.perf_counter() - t0, 1)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    args = sys.argv[1:]
    tilt = float(args[args.index("--pitch") + 1]) if "--pitch" in args else 0.0
    print(json.dumps(main("--quick" in args, tilt), indent=1))
