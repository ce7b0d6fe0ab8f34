"""The U-Net segmenter: trained with torch on synthetic tiles, run from ONNX without torch."""
import json
import subprocess
import sys

import numpy as np
import pytest
import rasterio

from mission.maps import prioritymap as pm
from mission.maps.orchard import synth_orthomosaic
from mission.maps.ortho import read_raster

torch = pytest.importorskip("torch", reason="the [unet] extra (torch) is not installed")
pytest.importorskip("onnxruntime", reason="the [unet] extra (onnxruntime) is not installed")

BANDS = ["B", "G", "R", "RE", "NIR"]
# one worker for the module, so the model is trained once (about 40 s), not once per worker its tests land on;
# on one thread, so that it does not starve the real-time flights on the other worker
pytestmark = pytest.mark.xdist_group("unet")


def make(tmp, name, heading, seed):
    b, m, p, _ = synth_orthomosaic((20.0, 24.0), 0.05, heading, seed=seed)
    with rasterio.open(tmp / f"{name}.tif", "w", **p) as ds:
        ds.write(b)
    with rasterio.open(tmp / f"{name}_mask.tif", "w", **dict(p, count=1, dtype="uint8", nodata=255)) as ds:
        ds.write(m[None])
    return tmp / f"{name}.tif", tmp / f"{name}_mask.tif"


def iou(a, b, v):
    return ((a & b) & v).sum() / ((a | b) & v).sum()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("unet")
    ortho, mask = make(tmp, "a", 20.0, 0)
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "train-segmenter", str(ortho), "--labels", str(mask),
                        "--steps", "150", "--threads", "1", "--out", str(tmp / "unet.onnx")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return tmp, r.stdout


def test_unet_is_small_and_learns(trained):
    _tmp, out = trained
    params = int(out.split("U-Net: ")[1].split()[0])
    assert params <= 2_000_000
    first, last = (float(x) for x in out.split("loss ")[1].split(" over")[0].split(" -> "))
    assert last < 0.5 * first


def test_unet_segments_an_unseen_orchard_without_torch(trained):
    tmp, _ = trained
    ortho, mask = make(tmp, "b", 75.0, 7)
    # run inference in a process where torch cannot be imported
    code = ("import sys, numpy as np; sys.modules['torch'] = None\n"
            "from mission.maps.ortho import read_raster; from mission.maps.unet import segment_unet\n"
            f"r = read_raster({str(ortho)!r}, {BANDS!r}); np.save({str(tmp / 'seg.npy')!r}, segment_unet(r, {str(tmp / 'unet.onnx')!r}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    seg = np.load(tmp / "seg.npy")
    rr = read_raster(ortho, BANDS)
    gt = pm.mask_canopy(read_raster(mask))
    assert iou(seg, gt, rr.valid) >= 0.85
    assert not seg[~rr.valid].any()
    # and through the CLI, into a priority map
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "priority-map", str(ortho), "--segmenter", "unet",
                        "--model", str(tmp / "unet.onnx"), "--out", str(tmp / "p.tif")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "rows at" in r.stdout


def test_unet_model_records_what_it_was_trained_on(trained):
    import onnx

    tmp, _ = trained
    meta = {p.key: p.value for p in onnx.load(str(tmp / "unet.onnx")).metadata_props}
    assert meta["bands"] == "B,G,R,RE,NIR" and "a.tif" in meta["trained_on"]
    assert len(json.loads(meta["mean"])) == 5
