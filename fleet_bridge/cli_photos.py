"""The photogrammetry commands: `render` (a run's photos of the 3-D orchard) and `reconstruct` (COLMAP on them)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cli_types import positive_arg, positive_int


def cmd_render(args: argparse.Namespace) -> int:
    from .render import render_run

    dest = render_run(args.run_dir, args.out, width=args.width, quiet=args.quiet, threads=args.threads)
    print(f"photos: {dest}")
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from .reconstruct import reconstruct

    say = None if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    q = reconstruct(args.run_dir, args.out, args.photos, poses=args.poses, radius=args.radius, threads=args.threads,
                    say=say)
    sides = ", ".join(f"{100 * s:.0f}" for s in q["completeness_sides"])
    acc = q["accuracy_median_m"]
    print(f"{q['images']} photos ({100 * q['images_registered_share']:.0f} % registered, {q['poses']} poses): "
          f"{q['canopy_points']} canopy points, median error {'-' if acc is None else f'{1000 * acc:.0f} mm'}; "
          f"completeness within {q['radius_m']:g} m: top {100 * q['completeness_top']:.0f} %, sides by azimuth "
          f"[{sides}] %; track length {q['track_length_mean']:.1f}, triangulation angle median "
          f"{q['triangulation_angle_median_deg']:.1f} deg")
    print(f"{Path(args.out) / 'reconstruction.json'}, {Path(args.out) / 'reconstruction.png'}")
    return 0


def photo_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render the photos of a run (images.csv) from the synthetic 3-D orchard")
    p.add_argument("run_dir")
    p.add_argument("--out", help="where the photos go (default RUN_DIR/photos)")
    p.add_argument("--width", type=positive_int, default=1000, help="image width in pixels (default 1000; the "
                   "height follows camera.resolution)")
    p.add_argument("--threads", type=positive_int, help="default: every core")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("reconstruct", help="reconstruct a run's rendered photos with COLMAP and score the canopy "
                       "recovered (needs the reconstruct extra)")
    p.add_argument("run_dir")
    p.add_argument("--out", required=True)
    p.add_argument("--photos", help="the rendered photos (default RUN_DIR/photos)")
    p.add_argument("--poses", choices=["known", "estimated"], default="known",
                   help="known: triangulate from the flight's recorded poses (default); estimated: COLMAP's "
                   "incremental mapping, aligned to the geotags")
    p.add_argument("--radius", type=positive_arg, default=0.1,
                   help="completeness: a surface sample is recovered with a point this close, m (default 0.1)")
    p.add_argument("--threads", type=positive_int, help="default: every core")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_reconstruct)
