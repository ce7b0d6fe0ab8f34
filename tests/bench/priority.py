"""Priority-map benchmark: the seed's field at 1.75 cm, and a 20,000 x 20,000 px RGB orthophoto.

    python tests/bench/priority.py           # the seed's field (5 bands, about 3,400 x 5,600 px); one JSON object
    python tests/bench/priority.py --large   # also the 20,000 x 20,000 px ortho (writes ~1 GB to a temp dir)

Peak memory is the process's peak resident set (GDAL's buffers included), each
chain measured in a fresh process so one does not inherit the other's peak.
"""
import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rasterio

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def chain(path: str, bands: str, index: str, nodata: float | None) -> dict:
    """One priority-map chain, timed; run in its own process by ``measure``."""
    from mission.maps import prioritymap as pm
    from mission.maps.ortho import Ortho, parse_bands
    from mission.maps.vegetation import IndexSegmenter

    t0 = time.perf_counter()
    with Ortho(path, parse_bands(bands), nodata) as src:
        seg = IndexSegmenter.fit(src.sample(pm.SAMPLE_SIDE), index)
        t_fit = time.perf_counter()
        res = pm.build_priority(src, seg)
        shape = src.shape
    pm.write_priority(Path(path).with_name("priority.tif"), res)
    total = time.perf_counter() - t0
    return {"pixels": [shape[1], shape[0]], "windows": res.windows, "fit_threshold_s": round(t_fit - t0, 2),
            "total_s": round(total, 2), "heading_deg": round(res.grid.heading, 2), "radii": res.radii,
            "peak_rss_mb": peak_rss_mb()}


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM: unlike ru_maxrss it is not inherited across exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024


def measure(path: Path, bands: str, index: str, nodata: float | None = None) -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); from tests.bench.priority import chain; "
            f"print(json.dumps(chain({str(path)!r}, {bands!r}, {index!r}, {nodata!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def seed_field(tmp: Path) -> dict:
    from mission.maps.orchard import synth_orthomosaic

    t0 = time.perf_counter()
    bands, _mask, profile, _ = synth_orthomosaic((57.0, 95.0), 0.0175, 0.0, seed=1, margin=1.0)
    gen_s = time.perf_counter() - t0
    path = tmp / "seed.tif"
    with rasterio.open(path, "w", **dict(profile, compress="none")) as ds:
        ds.write(bands)
    del bands
    return {"case": "seed 1.75 cm, 5 bands float32", "generate_s": round(gen_s, 2), "goal_s": 5.0,
            **measure(path, "B,G,R,RE,NIR", "ndvi")}


def large_rgb(tmp: Path, side: int = 20000, pixel: float = 0.0175) -> dict:
    """An ODM-like RGB orthophoto, tiled and compressed, with black borders and overviews, written by windows."""
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    path = tmp / "large.tif"
    t0 = time.perf_counter()
    prof = {"driver": "GTiff", "width": side, "height": side, "count": 3, "dtype": "uint8", "crs": "EPSG:32632",
            "transform": from_origin(400000.0, 5000000.0, pixel, pixel), "tiled": True, "blockxsize": 512,
            "blockysize": 512, "compress": "deflate", "photometric": "RGB", "BIGTIFF": "YES"}
    rng = np.random.default_rng(0)
    step = 2048
    with rasterio.open(path, "w", **prof) as ds:
        for r0 in range(0, side, step):
            h = min(step, side - r0)
            y = (r0 + np.arange(h)[:, None] + 0.5) * pixel
            for c0 in range(0, side, step):
                w = min(step, side - c0)
                x = (c0 + np.arange(w)[None, :] + 0.5) * pixel
                # hedgerows 2 m wide every 3.5 m, rows rotated 20 deg; black outside a disc (the survey)
                u = x * math.cos(0.35) + y * math.sin(0.35)
                canopy = (u % 3.5) < 2.0
                inside = (x - side * pixel / 2) ** 2 + (y - side * pixel / 2) ** 2 < (0.48 * side * pixel) ** 2
                g = np.where(canopy, 110, 95) + rng.integers(-8, 9, (h, w))
                r = np.where(canopy, 60, 100) + rng.integers(-8, 9, (h, w))
                b = np.where(canopy, 45, 70) + rng.integers(-8, 9, (h, w))
                block = np.stack([r, g, b]).clip(1, 255).astype(np.uint8) * inside[None]
                ds.write(block, window=Window(c0, r0, w, h))
        ds.build_overviews([4, 16, 64], rasterio.enums.Resampling.average)
    gen_s = time.perf_counter() - t0
    return {"case": f"RGB {side} x {side} px uint8, black borders", "generate_s": round(gen_s, 1),
            "goal_peak_mb": 4096, **measure(path, "R,G,B", "exg", 0.0)}


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", action="store_true", help="add the 20,000 x 20,000 px orthophoto")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        cases = [seed_field(Path(d))]
        if args.large:
            cases.append(large_rgb(Path(d)))
    print(json.dumps({"bench": "priority-map", "cases": cases}))
