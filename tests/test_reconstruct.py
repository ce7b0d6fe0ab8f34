"""The 3-D reconstruction: a short flight's photos rendered from the 3-D orchard and rebuilt by COLMAP (pycolmap),
scored against the true canopy; and photos from one direction recovering fewer of the canopy's sides than photos
from all around."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mission.camera.photos import Photos, cam_from_world, focal_px
from mission.camera.reconstruction import score, triangulation_angles
from mission.config import CameraConfig
from mission.coverage.grid import Box
from sim.orchard3d import Orchard3D

pycolmap = pytest.importorskip("pycolmap", reason="the reconstruct extra (pycolmap) is not installed")
# one thread each, so that rendering and COLMAP do not starve the real-time flights on the other worker (on two
# threads a PX4 test's links fell silent for 1.5 s beside them in a fresh clone)
ONE = ("--threads", "1")

MISSION = """preset = "ifac2022"
name = "tiny-orchard"
[field]
x = [0.0, 10.0]
y = [0.0, 10.0]
[fleet]
start = [[2.0, 1.0], [8.0, 1.0]]
z_c = 8.0
u_max = 2.0
[camera]
interval_s = 1.0
[run]
duration = 10.0
"""


def cli(*args):
    return subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *args], capture_output=True, text=True)


def test_the_scores_on_known_points():
    # a unit sphere's samples; points exactly on the north-facing half and 2 cm off it
    o = Orchard3D(Box(-2, 2, -2, 2), np.array([[0.0, 0.0, 1.5, 1.0, 1.0, 0.5]]), 0)
    s, n = o.surface_samples(0.05)
    np.testing.assert_allclose(np.linalg.norm(s - [0, 0, 1.5], axis=1), 1.0, atol=1e-9)
    north = s[(n[:, 1] > 0.3) & (np.abs(n[:, 2]) < 0.5)]
    pts = north + 0.02 * (north - [0, 0, 1.5])
    cams = [np.array([[0.0, 5.0, 8.0], [3.0, 5.0, 8.0]])] * len(pts)
    q = score(pts, np.full(len(pts), 2.0), triangulation_angles(pts, cams), s, n, images=4, registered=3)
    assert q["accuracy_median_m"] == pytest.approx(0.02, abs=1e-3)
    assert q["canopy_points"] == len(pts) and q["images_registered_share"] == 0.75
    sides = q["completeness_sides"]
    assert len(sides) == 8 and sides[2] > 0.5 and sides[6] == 0.0      # facing +y recovered, facing -y not
    assert q["completeness_top"] == 0.0
    # a point 1 m above the canopy is no canopy point
    q2 = score(np.array([[0.0, 0.0, 3.5]]), np.ones(1), np.zeros(1), s, n, images=1, registered=1)
    assert q2["canopy_points"] == 0 and q2["accuracy_median_m"] is None
    # triangulation angle: two cameras seen 90 deg apart
    assert triangulation_angles(np.zeros((1, 3)), [np.array([[1.0, 0, 0], [0, 1.0, 0]])])[0] == pytest.approx(90)


def test_a_rendered_photo_is_where_the_camera_looks():
    # a tree straight below a nadir camera fills the image centre; tilted 40 deg forward, the centre is ground
    o = Orchard3D(Box(0, 10, 0, 10), np.array([[5.0, 5.0, 1.6, 1.0, 0.9, 0.7]]), 0)
    from sim.render import Renderer
    r = Renderer(o)
    cam = CameraConfig(interval_s=1.0)
    for pitch, canopy_in_centre in ((-90.0, True), (-50.0, False)):
        ph = Photos.from_rows([(1, 1, 0.0, 5.0, 5.0, 8.0, 0.0, pitch, 0.0)])
        img = r.render(cam_from_world(ph, 0.0)[0], (5.0, 5.0, 8.0), (160, 120), focal_px(cam, (160, 120)))
        px = img[60, 80].astype(int)
        assert (px[1] > px[0] + 15) == canopy_in_centre, px       # canopy is greener than grass and soil


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("recon")
    (d / "m.toml").write_text(MISSION)
    r = cli("simulate", "--mission", str(d / "m.toml"), "--planner", "aacc", "--quiet", "--out", str(d / "run"))
    assert r.returncode == 0, r.stderr
    return d / "run"


def test_a_short_flight_is_rendered_and_reconstructed(flight):
    n_photos = sum(1 for _ in open(flight / "images.csv")) - 1
    assert 18 <= n_photos <= 26
    r = cli("render", str(flight), "--width", "800", "--quiet", *ONE)
    assert r.returncode == 0, r.stderr
    names = [line.split(",")[-1].strip() for line in open(flight / "images.csv")][1:]
    assert all((flight / "photos" / n).stat().st_size > 50_000 for n in names)
    assert (flight / "photos" / "geo.txt").read_text().splitlines()[1].split()[0] == names[0]
    r = cli("reconstruct", str(flight), "--out", str(flight / "rec"), *ONE)
    assert r.returncode == 0, r.stderr
    q = json.loads((flight / "rec" / "reconstruction.json").read_text())
    for key in ("images", "images_registered_share", "canopy_points", "accuracy_median_m", "completeness_top",
                "completeness_sides", "track_length_mean", "triangulation_angle_median_deg"):
        assert key in q
    assert q["images"] == n_photos and q["images_registered_share"] > 0.9
    assert q["canopy_points"] > 300 and q["accuracy_median_m"] < 0.03
    print("short flight:", {k: q[k] for k in ("canopy_points", "accuracy_median_m", "completeness_top",
                                              "completeness_sides", "track_length_mean")})
    assert q["completeness_top"] > 0.5, q                    # most of the canopy top under the flight recovered
    assert q["coverage_quality"]["photos"] == n_photos       # the proxy for the same photos beside it
    assert len(q["completeness_sides"]) == 8 and q["track_length_mean"] >= 3
    assert (flight / "rec" / "reconstruction.png").stat().st_size > 20_000
    # photos missing: a clear error, exit 2
    (flight / "photos" / names[3]).unlink()
    r = cli("reconstruct", str(flight), "--out", str(flight / "rec2"), *ONE)
    assert r.returncode == 2 and "missing" in r.stderr and "render" in r.stderr


def _photos_from(run, poses, name):
    """A run directory beside ``run`` whose images.csv holds these (x, y, z, yaw, pitch) poses."""
    from fleet_bridge.images import write_images

    out = run.parent / name
    out.mkdir()
    for f in ("mission.toml", "field.npz"):
        (out / f).write_bytes((run / f).read_bytes())
    ph = Photos.from_rows([(1, k + 1, float(k), x, y, z, yaw, pitch, 0.0) for k, (x, y, z, yaw, pitch)
                           in enumerate(poses)])
    write_images(out, ph, [f"p{k:03d}.jpg" for k in range(len(poses))], [(0.0, 0.0, z) for *_, z, _, _ in poses])
    return out


def test_photos_from_one_direction_recover_fewer_sides_than_from_all_around(flight):
    from fleet_bridge.reconstruct import reconstruct
    from fleet_bridge.render import render_run

    # 16 photos 40 deg off nadir at 7 m, 0.8 m apart in strips looking at the orchard's middle: one strip of
    # 16 south of it, or four strips of 4 from the south, east, north and west
    def strip(side: float, n: int) -> list:
        a = math.radians(side)                  # where the strip lies, counter-clockwise from +x
        mid = np.array([5.0, 5.0]) + 6.5 * np.array([math.cos(a), math.sin(a)])
        along = np.array([-math.sin(a), math.cos(a)])
        yaw = (90.0 - side + 180.0) % 360       # compass yaw facing the middle
        return [(*(mid + along * 0.8 * (k - (n - 1) / 2)), 7.0, yaw, -50.0) for k in range(n)]
    south = strip(270.0, 16)
    ring = [p for side in (270.0, 0.0, 90.0, 180.0) for p in strip(side, 4)]
    res = {}
    for name, poses in (("south", south), ("ring", ring)):
        run = _photos_from(flight, poses, name)
        render_run(run, width=800, quiet=True, threads=1)
        res[name] = reconstruct(run, run / "rec", threads=1)
    s, r = np.array(res["south"]["completeness_sides"]), np.array(res["ring"]["completeness_sides"])
    print("sides recovered from the south", s.round(3), "from all around", r.round(3))
    assert r.mean() > s.mean() and r.min() > s.min() + 0.15, (s, r)     # one direction leaves sides unseen
    assert r[2] > s[2] + 0.15, (s, r)         # the sides facing north (+y), away from every southern photo
    assert s[6] > s[2] + 0.3, s                # the southern photos see the south-facing sides best
