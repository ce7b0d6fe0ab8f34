"""Priority map from multispectral orthomosaics: synthetic (with ground truth) and real."""
import subprocess
import sys

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin
from scipy import ndimage

from mission.maps import prioritymap as pm
from mission.maps.orchard import rgb_orthophoto, synth_orthomosaic
from mission.maps.ortho import Ortho, parse_bands, read_raster
from mission.maps.priority import PriorityError, load_priority
from mission.maps.vegetation import IndexSegmenter, segment_index

from .conftest import DATA

BANDS = ["B", "G", "R", "RE", "NIR"]


def write(path, bands, profile):
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(bands)
    return path


def chain(path, bands=BANDS, index="ndvi", nodata=None, **kw) -> pm.PriorityResult:
    with Ortho(path, bands, nodata) as src:
        seg = IndexSegmenter.fit(src.sample(kw.get("sample_side", pm.SAMPLE_SIDE)), index)
        return pm.build_priority(src, seg, **kw)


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
    r = read_raster(src, BANDS)
    truth = read_raster(tmp_path / "m.tif")
    assert r.crs.is_projected and r.crs.to_epsg() == 32632
    seg = segment_index(r)
    gt = pm.mask_canopy(truth)
    v = r.valid & truth.valid
    iou = (seg & gt & v).sum() / ((seg | gt) & v).sum()
    assert iou >= 0.85, iou
    res = chain(src)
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
    r = read_raster(path, BANDS)
    with rasterio.open(path) as ds:
        raw = ds.read(1)
        footprint = raw != ds.nodata
    np.testing.assert_array_equal(r.valid, footprint)            # nodata footprint kept exactly
    assert 0.35 < footprint.mean() < 0.47
    seg = segment_index(r)
    assert not seg[~footprint].any()
    frac = seg[footprint].mean()
    assert 0.1 < frac < 0.8
    res = chain(path, cell=0.05)
    assert "opening 17.50 cm (5 px)" in res.radii                # the seed's 17.5 cm at 3.56 cm pixels
    np.testing.assert_array_equal(res.sample.valid, footprint)   # small enough to be its own sample
    assert not res.refined[~footprint].any()
    # the rows run diagonally; the independent brute-force estimate agrees
    ref = independent_heading(seg, footprint)
    assert angle_diff(res.grid.heading, ref) <= 3.0, (res.grid.heading, ref)
    assert 10 < res.grid.heading % 90 < 80                       # diagonal indeed
    # in the field frame the canopy lies along y: neighbours along y are alike, across x they alternate
    pr = res.priority
    along = np.nanmean(np.abs(np.diff(pr, axis=0)))
    across = np.nanmean(np.abs(np.diff(pr, axis=1)))
    assert across > 1.3 * along, (across, along)


def coarsen(src, gsd: float, dst):
    """The raster area-averaged to ``gsd`` metres per pixel, nodata kept."""
    with rasterio.open(src) as ds:
        f = gsd / ds.transform.a
        w, h = int(ds.width / f), int(ds.height / f)
        a = ds.read(out_shape=(ds.count, h, w), resampling=rasterio.enums.Resampling.average, masked=True)
        prof = dict(ds.profile, width=w, height=h, transform=ds.transform @ ds.transform.scale(ds.width / w, ds.height / h))
        with rasterio.open(dst, "w", **prof) as out:
            out.write(a.filled(ds.nodata))
    return dst


def independent_ndvi_correlation(ortho, priority_tif) -> float:
    """Correlation of a written priority map with the plain NDVI averaged into its cells by GDAL."""
    from rasterio.warp import reproject

    with rasterio.open(ortho) as ds, rasterio.open(priority_tif) as pt:
        b = ds.read(masked=True).astype(float)
        ndvi = ((b[4] - b[2]) / (b[4] + b[2])).filled(np.nan).astype(np.float32)
        pr = pt.read(1, masked=True).filled(np.nan)
        out = np.full(pr.shape, np.nan, np.float32)
        reproject(ndvi, out, src_transform=ds.transform, src_crs=ds.crs, dst_transform=pt.transform, dst_crs=pt.crs,
                  src_nodata=np.nan, dst_nodata=np.nan, resampling=rasterio.enums.Resampling.average)
    ok = np.isfinite(out) & np.isfinite(pr)
    assert ok.sum() > 100
    return float(np.corrcoef(out[ok], pr[ok])[0, 1])


@pytest.mark.parametrize("gsd, px", [(None, "5 px"), (0.10, "2 px"), (0.20, "1 px")])
def test_real_raster_keeps_its_rows_at_any_resolution(tmp_path, gsd, px):
    """The refinement is sized in metres: at 3.56, 10 and 20 cm the priority follows the canopy's NDVI."""
    src = DATA / "multispectral_rows_615.tif"
    ortho = src if gsd is None else coarsen(src, gsd, tmp_path / "coarse.tif")
    res = chain(ortho)
    assert f"opening 17.50 cm ({px})" in res.radii
    pm.write_priority(tmp_path / "p.tif", res)
    assert independent_ndvi_correlation(ortho, tmp_path / "p.tif") > 0.5
    if gsd is None:
        # the seed's radii in pixels (opening 35.6 cm here) erase the rows: the reason for metres
        with Ortho(ortho, BANDS) as o:
            r = pm.Radii(*(n * o.pixel for n in (5, 10, 10)))
            res_px = pm.build_priority(o, IndexSegmenter.fit(o.sample(4096), "ndvi"), radii=r)
        pm.write_priority(tmp_path / "px.tif", res_px)
        assert independent_ndvi_correlation(ortho, tmp_path / "px.tif") < 0.45


@pytest.mark.parametrize("alpha", [False, True])
def test_rgb_orthophoto_with_black_borders_or_alpha(tmp_path, alpha):
    bands, mask, profile, _ = synth_orthomosaic((20.0, 24.0), 0.05, 30.0, seed=2)
    rgb, prof = rgb_orthophoto(bands, profile, alpha)
    path = write(tmp_path / "rgb.tif", rgb, prof)
    names = ["R", "G", "B", "A"] if alpha else ["R", "G", "B"]
    nodata = None if alpha else 0
    if not alpha:
        # black borders without a tag are data until the user says otherwise
        with Ortho(path, names) as o:
            assert o.sample(4096).valid.all()
    res = chain(path, names, "exg", nodata)
    foot = mask != 255
    np.testing.assert_array_equal(res.sample.valid, foot)
    gt = mask == 1
    iou = (res.raw & gt).sum() / ((res.raw | gt) & foot).sum()
    assert iou > 0.8, iou
    assert angle_diff(res.grid.heading, 30.0) <= 3.0
    w, h = res.grid.extent
    assert abs(w - 20.0) < 0.7 and abs(h - 24.0) < 0.7
    assert np.isfinite(res.priority).mean() > 0.95
    # rows along y in the field frame
    pr = res.priority
    assert np.nanmean(np.abs(np.diff(pr, axis=1))) > 1.5 * np.nanmean(np.abs(np.diff(pr, axis=0)))
    if alpha:   # the alpha band found by the file's colour interpretation, unnamed
        res2 = chain(path, ["R", "G", "B"], "exg")
        np.testing.assert_allclose(res2.priority, res.priority, equal_nan=True)


@pytest.mark.parametrize("index", ["vari", "gli"])
def test_other_rgb_indices(tmp_path, index):
    bands, mask, profile, _ = synth_orthomosaic((16.0, 20.0), 0.05, 0.0, seed=4)
    rgb, prof = rgb_orthophoto(bands, profile, alpha=True)
    res = chain(write(tmp_path / "rgb.tif", rgb, prof), ["R", "G", "B", "A"], index)
    gt = mask == 1
    assert (res.raw & gt).sum() / ((res.raw | gt) & (mask != 255)).sum() > 0.7
    assert angle_diff(res.grid.heading, 0.0) <= 3.0


def test_windows_give_the_whole_raster_result(tmp_path):
    """Small windows with their halo reproduce the one-window result exactly, and edge cells need half their area."""
    bands, _mask, profile, _ = synth_orthomosaic((14.0, 18.0), 0.04, 20.0, seed=5)
    path = write(tmp_path / "o.tif", bands, profile)
    whole = chain(path)                                           # small enough: one window, its own sample
    one = chain(path, sample_side=150, tile=10 ** 6)              # as a large raster: a decimated sample
    tiled = chain(path, sample_side=150, tile=97)                 # ... and many windows
    assert tiled.windows > 20 and one.windows == 1
    np.testing.assert_allclose(tiled.priority, one.priority, rtol=1e-5, atol=1e-3, equal_nan=True)
    # the decimated sample gives the same heading and grid within a cell
    small = one
    assert angle_diff(small.grid.heading, whole.grid.heading) < 1.5
    # covering, and larger by at most a dilated sample pixel (18 cm) and a cell on each side
    assert 0 <= small.grid.extent[0] - whole.grid.extent[0] <= 2 * (2 * 0.18 + 0.3)
    assert abs(np.isfinite(small.priority).sum() - np.isfinite(whole.priority).sum()) < 0.03 * np.isfinite(
        whole.priority).sum()
    # cells on the footprint's edge: valid only with at least half of their area inside
    valid_cells = np.isfinite(whole.priority).sum()
    area = (bands[0] != -10000).sum() * 0.04 ** 2
    assert abs(valid_cells * 0.09 - area) < 0.08 * area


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
        read_raster(tmp_path / "nocrs.tif", BANDS)
    write(tmp_path / "three.tif", good[:3], dict(prof, count=3))
    with pytest.raises(PriorityError, match="three.tif: 3 band.*names 5"):
        read_raster(tmp_path / "three.tif", BANDS)
    five = write(tmp_path / "five.tif", good, prof)             # fewer names than bands: refused too
    with pytest.raises(PriorityError, match="five.tif: 5 band.*names 3"):
        read_raster(five, ["R", "G", "NIR"])
    with pytest.raises(PriorityError, match="band R named twice"):
        parse_bands("B,G,R,R,NIR")
    with pytest.raises(PriorityError, match="unknown band name.*SWIR"):
        parse_bands("B,G,SWIR,RE,NIR")
    assert parse_bands("b, g ,r,re,n") == BANDS
    write(tmp_path / "empty.tif", np.full((5, 40, 40), -10000.0, np.float32), prof)
    with pytest.raises(PriorityError, match="empty.tif: every pixel is nodata"):
        read_raster(tmp_path / "empty.tif", BANDS)
    write(tmp_path / "nan.tif", np.full((5, 40, 40), np.nan, np.float32), dict(prof, nodata=None))
    with pytest.raises(PriorityError, match="nan.tif: every pixel is nodata or NaN"):
        read_raster(tmp_path / "nan.tif", BANDS)
    write(tmp_path / "bare.tif", good, prof)                     # uniform soil: no canopy
    r = read_raster(tmp_path / "bare.tif", BANDS)
    with pytest.raises(PriorityError, match="bare.tif.*no canopy found"):
        segment_index(r)
    with Ortho(tmp_path / "bare.tif", BANDS) as src, pytest.raises(PriorityError, match="bare.tif: no canopy found"):
        pm.build_priority(src, lambda w: np.zeros_like(w.valid))
    m = np.zeros((1, 40, 40), np.uint8)
    m[0, 10:20] = 1
    m[0, 5, 5] = 7
    write(tmp_path / "mask7.tif", m, dict(prof, count=1, dtype="uint8", nodata=255))
    with pytest.raises(PriorityError, match="mask7.tif: a canopy mask holds 0.*found 7"):
        pm.mask_canopy(read_raster(tmp_path / "mask7.tif"))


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


def test_cli_rgb_black_borders_bad_bands_and_start_in_nodata(tmp_path):
    def fb(*a, rc=0):
        r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *a], capture_output=True, text=True)
        assert r.returncode == rc, r.stderr
        return r

    bands, _mask, profile, _ = synth_orthomosaic((18.0, 22.0), 0.05, 0.0, seed=6)
    rgb, prof = rgb_orthophoto(bands, profile)
    path = write(tmp_path / "odm_orthophoto.tif", rgb, prof)
    out = fb("priority-map", str(path), "--bands", "R,G,B", "--index", "exg", "--nodata", "0",
             "--out", str(tmp_path / "p.tif")).stdout
    assert "opening 17.50 cm (4 px)" in out and "at 5.00 cm per px" in out
    with rasterio.open(tmp_path / "p.tif") as ds:
        p = ds.read(1, masked=True)
        w, h = (float(v) for v in ds.tags()["FIELD_EXTENT_M"].split(","))
    assert abs(w - 18.0) < 0.7 and abs(h - 22.0) < 0.7        # the black borders are not field
    assert p.mask.mean() < 0.05 and p.max() > 200
    # --bands must describe the file: count and repeats
    r = fb("priority-map", str(path), "--bands", "R,G,B,NIR", "--out", str(tmp_path / "x.tif"), rc=2)
    assert "3 band(s), but --bands names 4" in r.stderr
    r = fb("priority-map", str(path), "--bands", "R,G,G", "--out", str(tmp_path / "x.tif"), rc=2)
    assert "band G named twice" in r.stderr
    r = fb("priority-map", str(path), "--bands", "R,G,B", "--index", "ndvi", "--out", str(tmp_path / "x.tif"), rc=2)
    assert "needs NIR, R" in r.stderr
    # a priority map with a nodata hole where drone 1 starts: simulate warns, and still runs
    arr = np.full((100, 60), 100.0)
    arr[-30:, :20] = np.nan                      # image rows from the top: the hole is at y < 9 m, x < 6 m
    np.save(tmp_path / "hole.npy", arr)
    mission = tmp_path / "m.toml"
    mission.write_text('[importance]\nsource = "raster"\nraster = "' + str(tmp_path / "hole.npy") +
                       '"\nraster_cell = 0.3\n[fleet]\nstart = [[3.0, 3.0], [12.0, 20.0]]\n')
    r = fb("simulate", "--mission", str(mission), "--duration", "2", "--out", str(tmp_path / "run"), "--quiet")
    assert "drone 1 at (3, 3) m starts in nodata" in r.stderr
    assert "drone 2" not in r.stderr
