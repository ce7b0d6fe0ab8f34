"""The photos of a run: images.csv, geo.txt for OpenDroneMap, and coverage_quality.json with its figure.

``images.csv`` columns: vehicle,index,t,lat,lon,alt,x,y,z,yaw_deg,pitch_deg,roll_deg,file
(alt above the ellipsoid origin's datum as the field frame's origin altitude plus z;
yaw clockwise from north; pitch in the gimbal convention, -90 = nadir). ``geo.txt``
is OpenDroneMap's image geolocation file: ``EPSG:4326``, then ``file lon lat alt
yaw pitch roll`` per photo. Photos from a real camera carry its file name; photos
of the virtual camera (simulation, or a vehicle without a camera) are named
``vehicle<k>_<index>.jpg`` and have no image behind them.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from mission.camera.photos import Photos, canopy_points, coverage_quality
from mission.config import Mission, load_mission
from mission.coverage.grid import Grid
from mission.errors import FleetBridgeError

QUALITY_KEYS = ("points", "views_median", "views_p10", "azimuth_sectors_median", "share_ge3_sectors",
                "max_triangulation_deg_median")
COLUMNS = ["vehicle", "index", "t", "lat", "lon", "alt", "x", "y", "z", "yaw_deg", "pitch_deg", "roll_deg", "file"]


def virtual_name(vehicle: int, index: int) -> str:
    return f"vehicle{vehicle}_{index:05d}.jpg"


def camera_name(vehicle: int, index: int) -> str:
    """A photo of a camera that reports no file name (ArduPilot's CAMERA_FEEDBACK): by vehicle and number."""
    return f"vehicle{vehicle}_camera_{index:05d}.jpg"


def write_images(run: Path, ph: Photos, files: list[str], geo: list[tuple[float, float, float]]) -> None:
    """images.csv and geo.txt: one row per photo, with its file name and (lat, lon, alt)."""
    with open(run / "images.csv", "w", newline="") as f, open(run / "geo.txt", "w") as g:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        g.write("EPSG:4326\n")
        for i in range(len(ph)):
            la, lo, al = geo[i]
            w.writerow([int(ph.vehicle[i]), int(ph.index[i]), f"{ph.t[i]:.3f}", f"{la:.8f}", f"{lo:.8f}", f"{al:.3f}",
                        f"{ph.x[i]:.3f}", f"{ph.y[i]:.3f}", f"{ph.z[i]:.3f}", f"{ph.yaw_deg[i]:.2f}",
                        f"{ph.pitch_deg[i]:.2f}", f"{ph.roll_deg[i]:.2f}", files[i]])
            g.write(f"{files[i]} {lo:.8f} {la:.8f} {al:.3f} {ph.yaw_deg[i]:.2f} {ph.pitch_deg[i]:.2f} "
                    f"{ph.roll_deg[i]:.2f}\n")


def read_rows(run: Path) -> list[tuple[tuple, str, tuple[float, float, float]]]:
    """images.csv as (Photos row, file, (lat, lon, alt)) per photo; none without the file."""
    path = Path(run) / "images.csv"
    if not path.exists():
        return []
    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            out.append(((int(r["vehicle"]), int(r["index"]), float(r["t"]), float(r["x"]), float(r["y"]),
                         float(r["z"]), float(r["yaw_deg"]), float(r["pitch_deg"]), float(r["roll_deg"])),
                        r["file"], (float(r["lat"]), float(r["lon"]), float(r["alt"]))))
    return out


def read_images(run: Path) -> Photos:
    rows = read_rows(run)
    return Photos.from_rows([r for r, _, _ in rows]) if rows else Photos.empty()


def _grid(a: np.ndarray) -> Grid:
    return Grid(float(a[0]), float(a[1]), float(a[2]), float(a[3]), int(a[4]), int(a[5]))


def _canopy(run: Path, m: Mission) -> np.ndarray:
    """Sample points of the run's priority (phi0 on the ground grid, or psi0 where there is no priority map)."""
    f = np.load(run / "field.npz")
    z = m.virtual_field.target_z
    if "phi0" in f:
        return canopy_points(_grid(f["ground"]), f["phi0"], z)
    return canopy_points(_grid(f["grid"]), np.load(run / "psi" / "psi0.npy"), z)


def quality_of(run: Path, m: Mission, ph: Photos) -> dict:
    """coverage_quality() of the run's photos ``ph`` over its canopy points, with ``per_point``."""
    assert m.camera is not None
    return coverage_quality(_canopy(run, m), ph, m.camera, m.field.heading_deg)


def quality(run: str | Path, figure: bool = True) -> dict:
    """`fleet-bridge coverage-quality RUN`: coverage_quality.json (and its figure) from images.csv."""
    run = Path(run)
    m = load_mission(path=run / "mission.toml")
    if m.camera is None:
        raise FleetBridgeError(f"{run}: the mission has no [camera]: no photos to judge")
    ph = read_images(run)
    q = quality_of(run, m, ph)
    per = q.pop("per_point")
    q["camera"] = m.camera.model_dump()
    (run / "coverage_quality.json").write_text(json.dumps(q, indent=2))
    if figure and len(per["x"]):
        _figure(run, per, ph)
    return q


def _figure(run: Path, per: dict, ph: Photos) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (run / "figures").mkdir(exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(11, 6), sharey=True)
    for a, key, title, cmap in ((ax[0], "views", "photos seeing each canopy point", "viridis"),
                                (ax[1], "sectors", "azimuth sectors (of 8) seen from >= 10 deg off nadir", "magma")):
        sc = a.scatter(per["x"], per["y"], c=per[key], s=4, cmap=cmap, vmin=0,
                       vmax=8 if key == "sectors" else None)
        a.plot(ph.x, ph.y, ".", ms=1, color="0.6", alpha=0.4)
        a.set_title(title, fontsize=10)
        a.set_aspect("equal")
        a.set_xlabel("x (m)")
        fig.colorbar(sc, ax=a, shrink=0.8)
    ax[0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(run / "figures" / "coverage_quality.png", dpi=110)
    plt.close(fig)
