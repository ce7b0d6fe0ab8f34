"""Photos: the camera geometry, the coverage-quality measures on poses with known answers, and the files a run
writes (images.csv, geo.txt, coverage_quality.json) checked against the flown track."""
import asyncio
import csv
import itertools
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mission.camera.photos import Photos, VirtualCamera, canopy_points, compass, coverage_quality, forward
from mission.config import CameraConfig, load_mission
from mission.coverage.grid import Grid

CAM = CameraConfig(hfov_deg=73.7, vfov_deg=53.1, interval_s=1.0)


def photos(poses, yaw=0.0, pitch=-90.0):
    """(x, y, z) poses on vehicle 1."""
    return Photos.from_rows([(1, k + 1, float(k), x, y, z, yaw, pitch, 0.0) for k, (x, y, z) in enumerate(poses)])


def views_of(points, ph, heading=0.0, cam=CAM):
    return coverage_quality(np.asarray(points, float), ph, cam, heading)["per_point"]["views"]


def test_footprint_of_a_nadir_photo():
    # at 10 m: half-widths 10 tan(36.85 deg) = 7.49 m across the track (x for yaw 0), 10 tan(26.55) = 5.0 m along it
    ph = photos([(0.0, 0.0, 10.0)])
    pts = [(0, 0, 0), (7.3, 0, 0), (7.7, 0, 0), (0, 4.9, 0), (0, -5.1, 0), (-7.3, 4.9, 0)]
    assert views_of(pts, ph).tolist() == [1, 1, 0, 1, 0, 1]
    # yawed east (90 deg): the long side now lies along y
    ph = photos([(0.0, 0.0, 10.0)], yaw=90.0)
    assert views_of([(0, 7.3, 0), (7.3, 0, 0), (4.9, 0, 0)], ph).tolist() == [1, 0, 1]
    # a field whose rows run 90 deg east: the same compass yaw is +y in the field frame
    np.testing.assert_allclose(forward(np.array([90.0]), 90.0), [[0.0, 1.0]], atol=1e-12)
    assert compass(np.array([1.0]), np.array([0.0]), 30.0)[0] == pytest.approx(120.0)


def test_a_tilted_camera_looks_ahead():
    nadir = photos([(0.0, 0.0, 10.0)])
    tilted = photos([(0.0, 0.0, 10.0)], pitch=-60.0)          # 30 deg forward of nadir
    ahead = [(0.0, 10 * math.tan(math.radians(30)), 0.0), (0.0, -3.0, 0.0)]
    assert views_of(ahead, nadir).tolist() == [0, 1]
    assert views_of(ahead, tilted).tolist() == [1, 0]           # 5.8 m ahead in, 3 m behind out (3.4 deg left)


def test_sectors_and_triangulation_from_known_poses():
    # four photos 3 m from the point, north, east, south, west: 16.7 deg off nadir, four sectors
    ring = [(0, 3, 10), (3, 0, 10), (0, -3, 10), (-3, 0, 10)]
    q = coverage_quality(np.array([[0.0, 0.0, 0.0]]), photos(ring), CAM, 0.0)
    assert q["per_point"]["views"][0] == 4 and q["per_point"]["sectors"][0] == 4
    assert q["max_triangulation_deg_median"] == pytest.approx(2 * math.degrees(math.atan(0.3)), abs=0.01)
    # straight above (0 deg) and 1 m off (5.7 deg): views, but no direction is off nadir enough
    q = coverage_quality(np.array([[0.0, 0.0, 0.0]]), photos([(0, 0, 10), (1, 0, 10)]), CAM, 0.0)
    assert q["per_point"]["sectors"][0] == 0 and q["views_median"] == 2
    # one view: no triangulation
    q = coverage_quality(np.array([[0.0, 0.0, 0.0]]), photos([(0, 3, 10)]), CAM, 0.0)
    assert q["max_triangulation_deg_median"] == 0.0 and q["share_ge3_sectors"] == 0.0
    # no photos at all
    q = coverage_quality(np.array([[0.0, 0.0, 0.0]]), Photos.empty(), CAM, 0.0)
    assert q["views_median"] == 0 and q["share_seen"] == 0.0


def test_triangulation_is_the_widest_pair_among_many():
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-6, 6, 40), rng.uniform(-4, 4, 40), np.full(40, 10.0)])
    q = coverage_quality(np.array([[0.0, 0.0, 0.0]]), photos([tuple(p) for p in poses]), CAM, 0.0)
    rays = poses / np.linalg.norm(poses, axis=1, keepdims=True)
    seen = q["per_point"]["views"][0]
    exact = max(math.degrees(math.acos(np.clip(a @ b, -1, 1))) for a in rays for b in rays)
    assert seen == 40
    assert exact - 3.0 <= q["max_triangulation_deg_median"] <= exact + 1e-9


def test_canopy_points_and_the_virtual_camera():
    g = Grid(0.0, 0.0, 0.5, 0.5, 40, 20)
    pri = np.zeros(g.shape)
    pri[10:20, :] = 200.0
    pts = canopy_points(g, pri, 0.0)
    assert len(pts) == 200 and pts[:, 0].min() == pytest.approx(5.25) and pts[:, 0].max() == pytest.approx(9.75)
    assert len(canopy_points(g, pri, 0.0, max_points=50)) <= 50
    cam = VirtualCamera(CameraConfig(interval_s=1.0), 2, 0.0)
    for k in range(101):                       # 5 s at 20 Hz; drone 2 climbs for the first second
        t = k * 0.05
        obs = np.array([True, t >= 1.0])
        cam.update(t, np.array([[0.0, t], [5.0, 0.0]]), np.array([[0.0, 1.0], [0.0, 0.0]]), np.full(2, 10.0), obs)
    ph = Photos.from_rows(cam.rows)
    assert (ph.vehicle == 1).sum() == 6 and (ph.vehicle == 2).sum() == 5
    assert np.all(ph.yaw_deg[ph.vehicle == 1] == 0.0)           # flying north
    dist = VirtualCamera(CameraConfig(distance_m=2.0), 1, 0.0)
    for k in range(101):
        dist.update(k * 0.05, np.array([[0.0, k * 0.05]]), np.array([[0.0, 1.0]]), np.full(1, 10.0), np.array([True]))
    assert len(dist.rows) == 3                                  # at 0, 2 and 4 m


def test_simulate_writes_photos_on_the_track_and_their_quality(tmp_path):
    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "simulate", "--duration", "30", "--quiet",
                        "--out", str(run)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with open(run / "images.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["vehicle", "index", "t", "lat", "lon", "alt", "x", "y", "z", "yaw_deg", "pitch_deg",
                       "roll_deg", "file"]
    body = rows[1:]
    assert len(body) == 3 * 31                                  # one a second per drone, t = 0..30
    # each photo lies on its vehicle's track at its time
    ts = np.genfromtxt(run / "timeseries.csv", delimiter=",", names=True)
    for row in body[::7]:
        v, t, x, y = int(row[0]), float(row[2]), float(row[6]), float(row[7])
        k = np.argmin(np.abs(ts["t"] - t))
        assert abs(ts["t"][k] - t) < 1e-6
        assert math.hypot(ts[f"x{v}"][k] - x, ts[f"y{v}"][k] - y) < 1e-3
    geo = (run / "geo.txt").read_text().splitlines()
    assert geo[0] == "EPSG:4326" and len(geo) == len(body) + 1
    name, lon, lat, _alt, yaw, pitch, roll = geo[1].split()
    assert name == body[0][12] and abs(float(lat) - 44.5905) < 0.001 and abs(float(lon) - 7.4917) < 0.001
    assert float(pitch) == -90.0 and float(roll) == 0.0 and 0 <= float(yaw) < 360
    q = json.loads((run / "coverage_quality.json").read_text())
    for key in ("points", "views_median", "views_p10", "azimuth_sectors_median", "share_ge3_sectors",
                "max_triangulation_deg_median"):
        assert key in q
    assert q["points"] > 1000 and q["photos"] == len(body)
    assert (run / "figures" / "coverage_quality.png").stat().st_size > 10_000
    s = json.loads((run / "summary.json").read_text())
    assert s["photos"] == len(body) and s["coverage_quality"]["points"] == q["points"]
    # the command recomputes the same from the files
    out = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "coverage-quality", str(run)],
                         capture_output=True, text=True)
    assert out.returncode == 0 and f"{len(body)} photos" in out.stdout
    # a mission without a camera: no photos, and the command says why (exit 2)
    m = tmp_path / "nocam.toml"
    m.write_text("[fleet]\nstart = [[5.0, 0.5], [9.0, 0.5]]\n")
    assert load_mission(path=m).camera is None
    subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "simulate", "--mission", str(m), "--duration", "2",
                    "--quiet", "--out", str(tmp_path / "nocam")], check=True, capture_output=True)
    assert not (tmp_path / "nocam" / "images.csv").exists()
    out = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "coverage-quality", str(tmp_path / "nocam")],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "no [camera]" in out.stderr


def test_camera_config_is_validated():
    with pytest.raises(ValueError, match="interval_s or camera.distance_m"):
        CameraConfig()
    with pytest.raises(ValueError):
        CameraConfig(interval_s=1.0, hfov_deg=190.0)
    assert CameraConfig(interval_s=1.0, distance_m=3.0).distance_m == 3.0      # distance wins when both are set


async def test_mavsdk_camera_plugin_takes_a_photo_from_the_emulator():
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.camera import CameraAsync

    from sim.emulator import EmulatedFleet

    async with EmulatedFleet(1, base_port=15610, speed_factor=2.0) as fleet:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection("udpin://0.0.0.0:15610")
        systems = []
        for _ in range(100):
            systems = await sdk.get_systems()
            if systems:
                break
            await asyncio.sleep(0.1)
        cam = CameraAsync(systems[0])

        async def listed():
            async for cl in cam.subscribe_camera_list():
                if cl.cameras:
                    return cl.cameras

        cameras = await asyncio.wait_for(listed(), 15)
        assert [c.component_id for c in cameras] == [100]
        assert cameras[0].horizontal_resolution_px == 4000 and cameras[0].model_name == "emulated mapping camera"

        async def first_capture():
            async for ci in cam.subscribe_capture_info():
                return ci

        got = asyncio.create_task(first_capture())
        await asyncio.sleep(0.3)
        await cam.take_photo(100)
        ci = await asyncio.wait_for(got, 10)
        assert ci.is_success and ci.index == 0 and ci.file_url == "IMG_01_00000.JPG"
        assert ci.position.latitude_deg == pytest.approx(47.397742, abs=1e-6)
        assert ci.attitude_euler_angle.pitch_deg == pytest.approx(-90.0, abs=0.1)      # nadir
        assert len(fleet.vehicles[0].camera.captured) == 1


@pytest.mark.parametrize("camera, distance", [(True, None), (False, None), (True, 3.0)])
async def test_flight_records_what_the_cameras_report(tmp_path, camera, distance):
    """With a camera component the bridge starts it (at the interval, or by distance through the autopilot)
    and records every CAMERA_IMAGE_CAPTURED on the flown track; without one, the virtual camera takes its
    place and the events say so."""
    from fleet_bridge.flight import demo

    from .test_bridge import SMALL, events

    over = {**SMALL, "run": {"duration": 20.0}} | ({"camera": {"distance_m": distance}} if distance else {})
    m = load_mission(preset="ifac2022", overrides=over)
    s = await demo(3, tmp_path, "pymavlink", base_port=15620 + 10 * camera + 20 * bool(distance), speed_factor=2.0,
                   mission=m, fleet_options={"camera": camera})
    assert s["outcome"] == "completed"
    kinds = [e["event"] for e in events(tmp_path)]
    assert kinds.count("camera_start" if camera else "camera_virtual") == 3
    rows = list(csv.DictReader((tmp_path / "images.csv").read_text().splitlines()))
    assert s["photos"] == len(rows) and s["photos_captured"] == (len(rows) if camera else 0)
    assert all(r["file"].startswith("IMG_") == camera for r in rows)
    for v in (1, 2, 3):
        mine = [r for r in rows if int(r["vehicle"]) == v]
        if distance:        # at least 3 m between consecutive photos, and photos all along the track
            gaps = [math.hypot(float(a["x"]) - float(b["x"]), float(a["y"]) - float(b["y"]))
                    for a, b in itertools.pairwise(mine)]
            assert len(mine) >= 8 and min(gaps) >= 3.0 - 0.3
        else:
            assert 19 <= len(mine) <= 23                           # one a second over 20 s of coverage
        assert [int(r["index"]) for r in mine] == list(range(1, len(mine) + 1))
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    for r in rows[::5]:
        k = np.argmin(np.abs(ts["t"] - float(r["t"])))
        v = int(r["vehicle"])
        # on the track: within what the vehicle flies between a photo and the nearest recorded tick
        assert math.hypot(ts[f"x{v}"][k] - float(r["x"]), ts[f"y{v}"][k] - float(r["y"])) < 0.6
    assert json.loads((tmp_path / "coverage_quality.json").read_text())["photos"] == len(rows)
