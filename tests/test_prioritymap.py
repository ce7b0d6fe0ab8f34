"""Priority map from multispectral orthomosaics: synthetic (with ground truth) and real."""
import subprocess
import sys

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin
from scipy import ndimage

from mission import prioritymap as pm
from mission.priority import PriorityError, load_priority
from sim.orchard import synth_orthomosaic

from .conftest import DATA

BANDS = ["B", "G", "R", "RE", "NIR"]


def write(path, bands, profile):
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(bands)
    return path


def independent_heading(mask: np.ndarray, footprint: np.ndarray) -> float:
    """Bearing of the rows by brute force: the image rotation whose line-by-line canopy fraction varies most.

    Fractions (canopy over footprint per line) keep the footprint's own shape out of it.
    """
    best, arg = -1.0, 0.0
    for ang in np.arange(0.0, 180.0, 0.5):
        rot = ndimage.rotate((mask & footprint).astype(float), ang, reshape=True, order=1)
        foot = ndimage.rotate(footprint.astype(float), ang, reshape=True, order=1)
        cs, fs = rot.sum(axis=0), foot.sum(axis=0)
        keep = fs > 0.3 * fs.max()
        v = (cs[keep] / fs[keep]).var()
        if v > best:
            best, arg = v, ang
    return arg % 180.0


def angle_diff(a, b):
    d = abs(a - b) % 180.0
    return min(d, 180.0 - d)


@pytest.mark.parametrize("heading, crs", [(0.0, "utm"), (35.0, "utm"), (120.0, "EPSG:4326"), (75.0, "EPSG:4326")])
def test_synthetic_orthomosaic(tmp_path, heading, crs):
    bands, mask, profile, _ = synth_orthomosaic((24.0, 30.0), 0.05, heading, crs=crs, seed=int(heading))
    src = write(tmp_path / "o.tif", bands, profile)
    write(tmp_path / "m.tif", mask[None], dict(profile, count=1, dtype="uint8", nodata=255))
    r = pm.read_raster(src, BANDS)
    truth = pm.read_raster(tmp_path / "m.tif")
    assert r.crs.is_projected and r.crs.to_epsg() == 32632
    seg = pm.segment_ndvi_otsu(r)
    gt = pm.mask_canopy(truth)
    v = r.valid & truth.valid
    iou = (seg & gt & v).sum() / ((seg | gt) & v).sum()
    assert iou >= 0.85, iou
    res = pm.build_priority(r, seg)
    assert angle_diff(res.grid.heading, heading) <= 3.0
    # the field frame: 24 m across the rows, 30 m along them
    w, h = res.grid.extent
    assert abs(w - 24.0) < 0.7 and abs(h - 30.0) < 0.7
    out = tmp_path / "p.tif"
    pm.write_priority(out, res)
    with rasterio.open(out) as ds:
        assert ds.crs == r.crs and ds.nodata == pm.NODATA_OUT
        a = ds.read(1)
        tags = ds.tags()
    good = a != pm.NODATA_OUT
    assert good.mean() > 0.95 and a[good].min() >= 0 and a[good].max() <= 255
    assert float(tags["FIELD_HEADING_DEG"]) == pytest.approx(res.grid.heading, abs=1e-3)
    lat, lon = (float(x) for x in tags["FIELD_ORIGIN"].split(","))
    assert abs(lat - 44.590556) < 1e-3 and abs(lon - 7.491667) < 1e-3
    # read back as the mission's field-frame priority map: rows along y, so columns (fixed x) vary little
    p = load_priority(out)
    assert p.heading_deg == pytest.approx(res.grid.heading, abs=1e-3)
    vals = p.values
    assert vals.mean(axis=1).std() > 2 * vals.mean(axis=0)[15:-15].std()     # headlands (3 m) left out


def test_real_orthomosaic_rows(tmp_path):
    path = DATA / "multispectral_rows_615.tif"
    r = pm.read_raster(path, ["B", "G", "R", "RE", "NIR"])
    with rasterio.open(path) as ds:
        raw = ds.read(1)
        footprint = raw != ds.nodata
    np.testing.assert_array_equal(r.valid, footprint)            # nodata footprint kept exactly
    assert 0.35 < footprint.mean() < 0.47
    seg = pm.segment_ndvi_otsu(r)
    assert not seg[~footprint].any()
    frac = seg[footprint].mean()
    assert 0.1 < frac < 0.8
    res = pm.build_priority(r, seg, cell=0.05, close_radius=2, open_radius=3, mean_radius=3)
    assert np.all(np.isnan(res.smooth[~footprint])) and not res.refined[~footprint].any()
    # the rows run diagonally; the independent brute-force estimate agrees
    ref = independent_heading(seg, footprint)
    assert angle_diff(res.grid.heading, ref) <= 3.0, (res.grid.heading, ref)
    assert 10 < res.grid.heading % 90 < 80                       # diagonal indeed
    # in the field frame the canopy lies along y: neighbours along y are alike, across x they alternate
    pr = res.priority
    along = np.nanmean(np.abs(np.diff(pr, axis=0)))
    across = np.nanmean(np.abs(np.diff(pr, axis=1)))
    assert across > 1.5 * along, (across, along)


def test_independent_method_is_calibrated():
    _, mask, _profile, _ = synth_orthomosaic((20.0, 24.0), 0.08, 25.0, seed=3)
    assert angle_diff(independent_heading(mask == 1, mask != 255), 25.0) <= 2.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_morphology_and_filter_equal_scipy(seed):
    rng = np.random.default_rng(seed)
    m = ndimage.gaussian_filter(rng.random((120, 140)), 3) > 0.5
    valid = np.ones_like(m)
    valid[:, :25] = False                                         # a nodata strip
    valid[90:, 100:] = False
    for rc, ro in ((5, 10), (2, 4)):
        kc, ko = pm.disk(rc).astype(bool), pm.disk(ro).astype(bool)
        # reference: nodata neutral, outside the image too
        dil = lambda a, k: ndimage.binary_dilation(a & valid, k, border_value=0)
        ero = lambda a, k: ndimage.binary_erosion(a | ~valid, k, border_value=1)
        ref = dil(ero(ero(dil(m, kc), kc), ko) & valid, ko) & valid
        np.testing.assert_array_equal(pm.refine(m, valid, rc, ro), ref)
    k = pm.disk(6).astype(float)
    num = ndimage.convolve((m & valid).astype(float), k, mode="constant")
    den = ndimage.convolve(valid.astype(float), k, mode="constant")
    np.testing.assert_allclose(pm.mean_filter(m, valid, 6)[valid], (num / den)[valid], atol=1e-5)
    assert np.all(np.isnan(pm.mean_filter(m, valid, 6)[~valid]))
    assert pm.disk(1).tolist() == [[0, 1, 0], [1, 1, 1], [0, 1, 0]]    # x^2 + y^2 <= r^2


def test_bad_inputs_name_the_file(tmp_path):
    prof = dict(driver="GTiff", width=40, height=40, count=5, dtype="float32", nodata=-10000.0,
                crs="EPSG:32632", transform=from_origin(400000, 5000000, 0.05, 0.05))
    good = np.full((5, 40, 40), 0.2, np.float32)
    nocrs = dict(prof)
    nocrs.pop("crs")
    nocrs.pop("transform")
    write(tmp_path / "nocrs.tif", good, nocrs)
    with pytest.raises(PriorityError, match="nocrs.tif: the raster has no CRS"):
        pm.read_raster(tmp_path / "nocrs.tif", BANDS)
    write(tmp_path / "three.tif", good[:3], dict(prof, count=3))
    with pytest.raises(PriorityError, match="three.tif: 3 band.*names 5"):
        pm.read_raster(tmp_path / "three.tif", BANDS)
    write(tmp_path / "empty.tif", np.full((5, 40, 40), -10000.0, np.float32), prof)
    with pytest.raises(PriorityError, match="empty.tif: every pixel is nodata"):
        pm.read_raster(tmp_path / "empty.tif", BANDS)
    write(tmp_path / "nan.tif", np.full((5, 40, 40), np.nan, np.float32), dict(prof, nodata=None))
    with pytest.raises(PriorityError, match="nan.tif: every pixel is nodata or NaN"):
        pm.read_raster(tmp_path / "nan.tif", BANDS)
    write(tmp_path / "bare.tif", good, prof)                     # uniform soil: no canopy
    r = pm.read_raster(tmp_path / "bare.tif", BANDS)
    with pytest.raises(PriorityError, match="bare.tif: no canopy found"):
        pm.segment_ndvi_otsu(r)
    with pytest.raises(PriorityError, match="bare.tif: no canopy found"):
        pm.build_priority(r, np.zeros_like(r.valid))
    m = np.zeros((1, 40, 40), np.uint8)
    m[0, 10:20] = 1
    m[0, 5, 5] = 7
    write(tmp_path / "mask7.tif", m, dict(prof, count=1, dtype="uint8", nodata=255))
    with pytest.raises(PriorityError, match="mask7.tif: a canopy mask holds 0.*found 7"):
        pm.mask_canopy(pm.read_raster(tmp_path / "mask7.tif"))


def test_cli_priority_map_then_simulate(tmp_path):
    def fb(*a):
        r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *a], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return r.stdout

    fb("synth-orchard", "--out", str(tmp_path / "o.tif"), "--size", "20,24", "--heading", "60", "--crs", "EPSG:4326")
    out = fb("priority-map", str(tmp_path / "o.tif"), "--bands", "B,G,R,RE,N", "--out", str(tmp_path / "p.tif"))
    assert "rows at" in out and (tmp_path / "p.png").stat().st_size > 10_000
    # the mask route, with the generator's ground truth
    fb("priority-map", "--mask", str(tmp_path / "o_mask.tif"), "--out", str(tmp_path / "pm.tif"))
    fb("simulate", "--priority", str(tmp_path / "p.tif"), "--duration", "10", "--out", str(tmp_path / "run"),
       "--quiet")
    import tomllib
    mission = tomllib.loads((tmp_path / "run" / "mission.toml").read_text())
    assert abs(mission["field"]["heading_deg"] - 60) < 3
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "priority-map", str(tmp_path / "o.tif"),
                        "--bands", "B,G,R", "--out", str(tmp_path / "x.tif")], capture_output=True, text=True)
    assert r.returncode == 2 and "needs" in r.stderr
