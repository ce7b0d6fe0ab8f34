"""`fleet-bridge render RUN_DIR`: the photos of a run's images.csv, rendered from the 3-D orchard.

Each row of images.csv becomes a JPEG named by its ``file`` column, taken from
the recorded position and attitude with the mission's [camera] fields of view.
The image is rendered ``width`` pixels wide (the camera's own 4000 px would take
16x as long and add nothing a 2-core matcher can use); ``camera.json`` next to
the photos holds the pinhole intrinsics of that size, and ``geo.txt`` (copied
from the run) their geotags, as SfM tools expect.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mission.camera.photos import Photos, cam_from_world, focal_px
from mission.config import Mission, load_mission
from mission.errors import FleetBridgeError
from sim.orchard3d import Orchard3D

from .images import read_rows

DEFAULT_WIDTH = 1000


def orchard_of(run: Path) -> tuple[Mission, Orchard3D]:
    m = load_mission(path=run / "mission.toml")
    if m.camera is None:
        raise FleetBridgeError(f"{run}: the mission has no [camera]: no photos to render")
    if m.importance.source != "synthetic":
        raise FleetBridgeError(f"{run}: importance.source is {m.importance.source!r}: only the synthetic orchard "
                               "has a 3-D model to render")
    return m, Orchard3D.of_mission(m)


def photo_poses(run: Path, m: Mission) -> tuple[list[str], Photos, np.ndarray, np.ndarray]:
    """The run's photos from one read of images.csv: file names, the photos, and each one's camera rotation
    (cam_from_world, (M, 3, 3)) and centre (M, 3)."""
    rows = read_rows(run)
    if not rows:
        raise FleetBridgeError(f"{run}: no images.csv rows: the run took no photos")
    ph = Photos.from_rows([r for r, _, _ in rows])
    return ([name for _, name, _ in rows], ph, cam_from_world(ph, m.field.heading_deg),
            np.stack([ph.x, ph.y, ph.z], axis=1))


def image_size(m: Mission, width: int) -> tuple[int, int]:
    assert m.camera is not None
    w, h = m.camera.resolution
    return width, max(1, round(width * h / w))


def render_run(run: str | Path, out: str | Path | None = None, width: int = DEFAULT_WIDTH,
               quiet: bool = False, threads: int | None = None) -> Path:
    """Render every photo of the run into ``out`` (default RUN_DIR/photos) on ``threads`` cores (default all);
    returns that directory."""
    import numba

    from sim.render import Renderer

    cores = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]   # set from the machine at import
    numba.set_num_threads(min(threads or cores, cores))
    run = Path(run)
    m, orchard = orchard_of(run)
    names, _ph, rot, centre = photo_poses(run, m)
    if len(set(names)) != len(names) or any(Path(n).name != n or not n for n in names):
        raise FleetBridgeError(f"{run}/images.csv: file names must be unique plain names")
    dest = Path(out) if out is not None else run / "photos"
    dest.mkdir(parents=True, exist_ok=True)
    size = image_size(m, width)
    assert m.camera is not None
    f = focal_px(m.camera, size)
    r = Renderer(orchard)
    for i in tqdm(range(len(names)), desc="render", unit="photo", disable=quiet, file=sys.stderr):
        img = r.render(rot[i], centre[i], size, f)
        cv2.imwrite(str(dest / names[i]), np.ascontiguousarray(img[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 92])
    (dest / "camera.json").write_text(json.dumps({
        "model": "PINHOLE", "width": size[0], "height": size[1],
        "params": [f[0], f[1], size[0] / 2, size[1] / 2]}, indent=2))
    if (run / "geo.txt").exists():
        shutil.copyfile(run / "geo.txt", dest / "geo.txt")
    return dest
