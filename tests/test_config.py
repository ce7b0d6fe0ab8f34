"""Mission files, presets and the initial-importance sources."""

import cv2
import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from mission.config import MissionError, dump_mission, load_mission, preset_names
from mission.maps.priority import PriorityError, load_priority
from mission.sources import scenario_for


def test_preset_is_data_and_matches_the_seed():
    assert "ifac2022" in preset_names()
    m = load_mission(preset="ifac2022")
    assert m.fleet.start == [(5.0, 0.5), (7.5, 0.5), (10.0, 0.5)]
    c = m.controller
    assert (m.sensing.sigma, c.gamma, c.eps, c.d_ca, m.sensing.delta, c.a) == (1, 5000, 1e-4, 0.5, 5, 5)
    assert (m.fleet.z_c, m.fleet.u_max, m.run.dt) == (10, 5, 0.05)


@pytest.mark.parametrize("over, key, allowed", [
    ({"sensing": {"sigma": -1}}, "sensing.sigma", "greater than 0"),
    ({"controller": {"nominal": "wild"}}, "controller.nominal", "'zero' or 'centroid'"),
    ({"importance": {"update": "rk4"}}, "importance.update", "'exact' or 'euler'"),
    ({"controller": {"polygon_sides": 8}}, "controller.polygon_sides", "greater than or equal to 16"),
    ({"field": {"x": [10, 0]}}, "field.x", "max > min"),
    ({"controller": {"gama": 3}}, "controller.gama", "Extra inputs"),
])
def test_bad_values_name_key_value_and_what_is_allowed(over, key, allowed):
    with pytest.raises(MissionError) as e:
        load_mission(preset="ifac2022", overrides=over)
    msg = str(e.value)
    assert key in msg and allowed in msg
    value = next(iter(next(iter(over.values())).values()))
    assert repr(value) in msg


def test_gain_too_high_for_the_tick_rate_is_refused():
    with pytest.raises(MissionError, match="box_gain"):
        load_mission(preset="ifac2022", overrides={"controller": {"box_gain": 40.0}})


def test_toml_and_yaml_files_extend_presets(tmp_path):
    t = tmp_path / "m.toml"
    t.write_text('preset = "ifac2022"\nname = "mine"\n[sensing]\nsigma = 0.6\n')
    y = tmp_path / "m.yaml"
    y.write_text("preset: ifac2022\nname: mine\nsensing:\n  sigma: 0.6\n")
    a, b = load_mission(path=t), load_mission(path=y)
    assert a == b and a.sensing.sigma == 0.6 and a.controller.gamma == 5000
    # the dumped mission reads back to the same model
    again = tmp_path / "again.toml"
    again.write_text(dump_mission(a))
    assert load_mission(path=again) == a


def test_unreadable_mission_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[fleet\nstart = 1")
    with pytest.raises(MissionError, match="bad.toml: not valid TOML"):
        load_mission(path=bad)
    with pytest.raises(MissionError, match="not found"):
        load_mission(path=tmp_path / "none.toml")


def test_start_positions_checked(tmp_path):
    m = load_mission(preset="ifac2022", overrides={"fleet": {"start": [[5.0, 0.5], [5.2, 0.5]]}})
    with pytest.raises(MissionError, match="drones 1 and 2 are 0.2 m apart"):
        scenario_for(m)
    m = load_mission(preset="ifac2022", overrides={"fleet": {"start": [[500.0, 0.5]]}})
    with pytest.raises(MissionError, match="outside the flight box"):
        scenario_for(m)


def test_psi0_grid_source(tmp_path, rng):
    arr = rng.random((40, 30)) * 100
    np.save(tmp_path / "psi0.npy", arr)
    over = {"field": {"x": [0.0, 30.0], "y": [0.0, 22.5]}, "fleet": {"start": [[5.0, 5.0]]},
            "importance": {"source": "psi0", "psi0": {"path": str(tmp_path / "psi0.npy"),
                                                      "x": [0.375, 29.625], "y": [0.375, 22.125],
                                                      "cell": [0.75, 0.75]}}}
    sc = scenario_for(load_mission(preset="ifac2022", overrides=over))
    assert sc.grid.shape == (40, 30)
    np.testing.assert_allclose(sc.grid.xc[[0, -1]], [0.375, 29.625])
    assert sc.state.psi.reshape(40, 30)[3, 7] == arr[3, 7]
    over["importance"]["psi0"]["cell"] = [0.5, 0.75]
    with pytest.raises(MissionError, match="cell"):
        scenario_for(load_mission(preset="ifac2022", overrides=over))


def _mission_small():
    return load_mission(preset="ifac2022", overrides={"fleet": {"start": [[2.0, 2.0]]}})


def test_priority_rasters_npy_png_geotiff_agree(tmp_path, rng):
    img = (rng.random((50, 40)) * 255).astype(np.uint8)     # 15 m along y, 12 m across
    np.save(tmp_path / "p.npy", img)
    cv2.imwrite(str(tmp_path / "p.png"), img)
    with rasterio.open(tmp_path / "p.tif", "w", driver="GTiff", width=40, height=50, count=1, dtype="uint8",
                       crs="EPSG:32632", transform=from_origin(400000, 5000015, 0.3, 0.3)) as ds:
        ds.write(img, 1)
    maps = [load_priority(tmp_path / "p.npy", 0.3), load_priority(tmp_path / "p.png", 0.3),
            load_priority(tmp_path / "p.tif")]
    for pm in maps:
        assert pm.grid.shape == (40, 50)
        np.testing.assert_array_equal(pm.values, maps[0].values)
    # row 0 of the image is the far end of the field (largest y)
    assert maps[0].values[0, -1] == img[0, 0]
    sc = scenario_for(_mission_small(), tmp_path / "p.tif")
    assert sc.field.x1 == pytest.approx(12.0) and sc.field.y1 == pytest.approx(15.0)


def test_priority_raster_errors(tmp_path):
    with rasterio.open(tmp_path / "nocrs.tif", "w", driver="GTiff", width=4, height=4, count=1,
                       dtype="float32") as ds:
        ds.write(np.ones((4, 4), np.float32), 1)
    with pytest.raises(PriorityError, match="nocrs.tif: the GeoTIFF has no CRS"):
        load_priority(tmp_path / "nocrs.tif")
    np.save(tmp_path / "nan.npy", np.full((5, 5), np.nan))
    with pytest.raises(PriorityError, match="nan.npy: no valid values"):
        load_priority(tmp_path / "nan.npy", 0.3)
    np.save(tmp_path / "zero.npy", np.zeros((5, 5)))
    with pytest.raises(PriorityError, match="zero everywhere"):
        load_priority(tmp_path / "zero.npy", 0.3)
    with pytest.raises(PriorityError, match="raster_cell"):
        load_priority(tmp_path / "zero.npy")
