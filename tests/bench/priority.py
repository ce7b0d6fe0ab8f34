"""Priority-map benchmark: the seed's field at 1.75 cm (about 5,600 x 3,400 px, 5 bands float32).

    python tests/bench/priority.py    # prints one JSON object
"""
import json
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import rasterio

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mission import prioritymap as pm
from sim.orchard import synth_orthomosaic


def run() -> dict:
    t0 = time.perf_counter()
    bands, mask, profile, _ = synth_orthomosaic((57.0, 95.0), 0.0175, 30.0, seed=1, margin=1.0)
    gen_s = time.perf_counter() - t0
    path = Path(tempfile.mkdtemp()) / "ortho.tif"
    with rasterio.open(path, "w", **dict(profile, compress="none")) as ds:
        ds.write(bands)
    shape = bands.shape
    del bands, mask
    tracemalloc.start()
    t0 = time.perf_counter()
    r = pm.read_raster(path, ["B", "G", "R", "RE", "NIR"])
    t_read = time.perf_counter()
    seg = pm.segment_ndvi_otsu(r)
    t_seg = time.perf_counter()
    res = pm.build_priority(r, seg)
    t_build = time.perf_counter()
    pm.write_priority(path.with_name("priority.tif"), res)
    total = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    unet_s = None
    try:
        from mission.unet import segment_unet, train

        model = path.with_name("unet.onnx")
        train(r, res.refined, model, steps=60)       # the weights do not matter for the timing
        t_u = time.perf_counter()
        segment_unet(r, model)
        unet_s = round(time.perf_counter() - t_u, 2)
    except ImportError:
        pass
    return {"bench": "priority-map", "pixels": [shape[2], shape[1]], "bands": shape[0], "generate_s": round(gen_s, 2),
            "read_s": round(t_read - t0, 2), "segment_s": round(t_seg - t_read, 2),
            "refine_filter_heading_resample_s": round(t_build - t_seg, 2), "total_s": round(total, 2),
            "peak_mb_traced": round(peak, 1), "heading_deg": round(res.grid.heading, 2),
            "unet_inference_s": unet_s}


if __name__ == "__main__":
    print(json.dumps(run()))
