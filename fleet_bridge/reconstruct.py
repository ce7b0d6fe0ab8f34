"""`fleet-bridge reconstruct RUN_DIR --out DIR`: the rendered photos through COLMAP, scored against the orchard.

COLMAP through pycolmap (the ``reconstruct`` extra): SIFT on the CPU, then
matching guided by the geotags (spatial: each photo against its nearest
neighbours by recorded position), then either

- ``known`` poses: the flight's recorded poses are taken as exact and points are
  triangulated (COLMAP's point triangulator, poses held fixed), or
- ``estimated``: incremental mapping from the images alone, the largest model
  then aligned to the geotags by a similarity transform.

The points are scored by mission/camera/reconstruction.py against the true
canopy surface of sim/orchard3d.py and written to ``reconstruction.json`` with
a figure, ``reconstruction.png``.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mission.camera.photos import half_fov_tan
from mission.camera.reconstruction import score, triangulation_angles
from mission.errors import FleetBridgeError

from .images import QUALITY_KEYS, quality_of
from .render import orchard_of, photo_poses

NEIGHBOURS = 24            # spatial matching: each photo against this many nearest by position
MAX_FEATURES = 4096


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError as e:
        raise FleetBridgeError("reconstruct needs COLMAP's Python package: pip install 'fleet-bridge[reconstruct]'") \
            from e
    pycolmap.logging.minloglevel = int(pycolmap.logging.ERROR)    # its per-image INFO lines; our stages are said
    return pycolmap


def reconstruct(run: str | Path, out: str | Path, photos: str | Path | None = None, poses: str = "known",
                radius: float = 0.1, threads: int | None = None, say: Callable[[str], None] | None = None) -> dict:
    """Reconstruct the run's photos into ``out`` and score them; returns reconstruction.json's content."""
    pc = _pycolmap()
    run, out = Path(run), Path(out)
    photos = Path(photos) if photos is not None else run / "photos"
    if poses not in ("known", "estimated"):
        raise FleetBridgeError(f"--poses {poses!r}: known or estimated")
    m, orchard = orchard_of(run)
    names, ph, rot, centre = photo_poses(run, m)
    missing = [n for n in names if not (photos / n).exists()]
    if missing:
        raise FleetBridgeError(f"{photos}: {len(missing)} of the run's photos missing (first {missing[0]}): "
                               "run fleet-bridge render first")
    cam = json.loads((photos / "camera.json").read_text())
    threads = threads or os.cpu_count() or 1
    say = say or (lambda text: None)

    out.mkdir(parents=True, exist_ok=True)
    db_path = out / "database.db"
    db_path.unlink(missing_ok=True)
    reader = pc.ImageReaderOptions(camera_model=cam["model"], camera_params=",".join(f"{p:.6f}" for p in cam["params"]))
    say(f"SIFT features of {len(names)} photos ({cam['width']} x {cam['height']} px, {threads} threads)")
    extraction = pc.FeatureExtractionOptions(num_threads=threads)
    extraction.sift.max_num_features = MAX_FEATURES
    extraction.sift.first_octave = 0
    pc.extract_features(db_path, photos, image_names=names, camera_mode=pc.CameraMode.SINGLE,
                        reader_options=reader, extraction_options=extraction, device=pc.Device.cpu)
    index = {n: i for i, n in enumerate(names)}
    db = pc.Database.open(db_path)
    images = db.read_all_images()
    for im in images:                      # the geotags, for spatial matching
        db.write_pose_prior(pc.PosePrior(
            position=centre[index[im.name]], coordinate_system=pc.PosePriorCoordinateSystem.CARTESIAN,
            corr_data_id=pc.data_t(sensor_id=pc.sensor_t(type=pc.SensorType.CAMERA, id=im.camera_id),
                                   id=im.image_id)))
    cameras = db.read_all_cameras()
    db.close()
    pairing = pc.SpatialPairingOptions(ignore_z=False, max_num_neighbors=NEIGHBOURS, num_threads=threads,
                                       max_distance=_overlap_distance(m, float(np.median(ph.z))))
    say(f"matching each photo with its {NEIGHBOURS} nearest by geotag (within {pairing.max_distance:.1f} m)")
    matching = pc.FeatureMatchingOptions(num_threads=threads)
    pc.match_spatial(db_path, matching_options=matching, pairing_options=pairing, device=pc.Device.cpu)

    sparse = out / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    say("triangulating from the recorded poses" if poses == "known" else "incremental mapping")
    if poses == "known":
        rec = pc.Reconstruction()
        for c in cameras:
            rec.add_camera_with_trivial_rig(c)
        for im in images:
            k = index[im.name]
            rec.add_image_with_trivial_frame(pc.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                             pc.Rigid3d(pc.Rotation3d(rot[k]), -rot[k] @ centre[k]))
        rec = pc.triangulate_points(rec, db_path, photos, sparse,
                                    options=pc.IncrementalPipelineOptions(num_threads=threads))
    else:
        opts = pc.IncrementalPipelineOptions(num_threads=threads, multiple_models=False)
        models = pc.incremental_mapping(db_path, photos, sparse, options=opts)
        if not models:
            raise FleetBridgeError(f"{photos}: COLMAP could not start a model from these photos")
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        reg = [rec.image(i).name for i in rec.reg_image_ids()]
        sim = pc.align_reconstruction_to_locations(rec, reg, centre[[index[n] for n in reg]], 3, pc.RANSACOptions(
            max_error=0.5))
        if sim is None:
            raise FleetBridgeError("the estimated model could not be aligned to the geotags")
        rec.transform(sim)
        rec.write(sparse)
    say(f"scoring {rec.num_points3D()} points against the true canopy")
    q = _score(rec, orchard, len(names), radius, m)
    q["poses"] = poses
    proxy = quality_of(run, m, ph)                       # the proxy next to the truth, for the same photos
    q["coverage_quality"] = {k: proxy[k] for k in ("photos", *QUALITY_KEYS)}
    per = q.pop("per_sample")
    (out / "reconstruction.json").write_text(json.dumps(q, indent=2))
    _figure(out, per, proxy["per_point"], centre, q)
    return q


def _overlap_distance(m: Any, height: float) -> float:
    """How far apart two photos may be and still share ground: the footprint's diagonal at that height."""
    th, tv = half_fov_tan(m.camera)
    return 2.0 * height * math.hypot(th, tv)


def _score(rec: Any, orchard: Any, images: int, radius: float, m: Any) -> dict:
    ids = list(rec.point3D_ids())
    pts = np.array([rec.point3D(i).xyz for i in ids]).reshape(-1, 3)
    centres = {i: rec.image(i).projection_center() for i in rec.reg_image_ids()}
    seen_by = [[e.image_id for e in rec.point3D(i).track.elements] for i in ids]
    tracks = [np.array([centres[k] for k in seen]) for seen in seen_by]
    lengths = np.array([len(seen) for seen in seen_by], float)
    seeing = {k for seen in seen_by for k in seen}
    samples, normals = orchard.surface_samples()
    return score(pts, lengths, triangulation_angles(pts, tracks), samples, normals, images, len(seeing),
                 radius=radius, region=m.field.box)


def _figure(out: Path, per: dict, proxy: dict, centre: np.ndarray, q: dict) -> None:
    """The proxy (azimuth sectors seeing each canopy point) beside the truth (the top recovered, the sides)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz, rec, top = per["xyz"], per["recovered"], per["top"]
    fig = plt.figure(figsize=(16, 5.5))
    a = fig.add_subplot(1, 3, 1)
    sc = a.scatter(proxy["x"], proxy["y"], c=proxy["sectors"], s=3, cmap="magma", vmin=0, vmax=8)
    fig.colorbar(sc, ax=a, shrink=0.8)
    cq = q["coverage_quality"]
    a.set_title(f"proxy: azimuth sectors seeing each canopy point (median {cq['azimuth_sectors_median']:g})",
                fontsize=10)
    b = fig.add_subplot(1, 3, 2, sharex=a, sharey=a)
    b.scatter(xyz[top & ~rec, 0], xyz[top & ~rec, 1], s=1, color="0.8", label="canopy top, not recovered")
    b.scatter(xyz[top & rec, 0], xyz[top & rec, 1], s=1, color="tab:green", label="canopy top, recovered")
    b.set_title(f"COLMAP: {100 * q['completeness_top']:.0f} % of the top within {q['radius_m']:g} m of a point",
                fontsize=10)
    b.legend(fontsize=7, markerscale=6, loc="upper right")
    for ax in (a, b):
        ax.plot(centre[:, 0], centre[:, 1], ".", ms=2, color="tab:red", alpha=0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    c = fig.add_subplot(1, 3, 3, projection="polar")
    sides = q["completeness_sides"]
    th = np.radians(np.arange(len(sides)) * 360 / len(sides))
    c.bar(th, [100 * s for s in sides], width=2 * math.pi / len(sides) * 0.9, color="tab:green", alpha=0.7)
    c.set_title("COLMAP: % of the sides recovered, by the azimuth they face (0 = +x)", fontsize=10, pad=18)
    fig.suptitle(f"{q['canopy_points']} canopy points from {q['images']} photos (red; {q['poses']} poses), "
                 f"median error {1000 * (q['accuracy_median_m'] or 0):.0f} mm", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(out / "reconstruction.png", dpi=110)
    plt.close(fig)
