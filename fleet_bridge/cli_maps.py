"""The priority-map commands: `priority-map`, `train-segmenter` and `synth-orchard`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mission.maps.priority import PriorityError

from .cli_types import finite_arg, latlon_arg, positive_arg, positive_int, positive_or_zero_arg, seed_arg, size_arg


def cmd_priority_map(args: argparse.Namespace) -> int:
    from mission.maps import prioritymap as pmap
    from mission.maps.ortho import Ortho, parse_bands
    from mission.maps.vegetation import INDEX_BANDS, IndexSegmenter

    out = Path(args.out)
    radii = pmap.Radii(args.closing_m, args.opening_m, args.average_m)
    if args.mask:
        src, segment = Ortho(args.mask, nodata=args.nodata), pmap.mask_canopy
    elif args.ortho:
        bands = parse_bands(args.bands)
        need = set(INDEX_BANDS[args.index]) if args.segmenter == "ndvi-otsu" else set()
        if not need <= set(bands):
            raise PriorityError(f"--bands {args.bands}: index {args.index} needs {', '.join(sorted(need))}")
        src = Ortho(args.ortho, bands, nodata=args.nodata)
        if args.segmenter == "unet":
            from mission.maps.unet import segment_unet
            if not args.model:
                raise PriorityError("--segmenter unet needs --model MODEL.onnx (fleet-bridge train-segmenter)")
            segment = lambda r: segment_unet(r, args.model)
        else:
            segment = IndexSegmenter.fit(src.sample(pmap.SAMPLE_SIDE), args.index)
    else:
        raise PriorityError("give an orthomosaic (ORTHO.tif --bands ...) or --mask CANOPY.tif")
    with src:
        h, w = src.shape
        print(f"{src.path}: {w} x {h} px, {src.crs}; refinement: {radii.describe(src.pixel)}", flush=True)

        def progress(done: int, total: int) -> None:
            if total > 4 and (done == total or done % max(1, total // 10) == 0):
                print(f"  windows {done}/{total}", file=sys.stderr, flush=True)

        res = pmap.build_priority(src, segment, args.cell, radii, progress=progress)
    pmap.write_priority(out, res)
    fig = out.with_suffix(".png")
    pmap.figure(fig, res)
    g = res.grid
    print(f"priority map: {out} ({g.shape[1]} x {g.shape[0]} cells of {args.cell} m, {src.crs}); "
          f"rows at {g.heading:.1f} deg, field {g.extent[0]:.1f} m x {g.extent[1]:.1f} m, "
          f"origin {res.origin_latlon[0]:.7f}, {res.origin_latlon[1]:.7f}")
    print(f"figure: {fig}")
    return 0


def cmd_train_segmenter(args: argparse.Namespace) -> int:
    from mission.maps import prioritymap as pmap
    from mission.maps.ortho import parse_bands, read_raster
    from mission.maps.unet import train
    from mission.maps.vegetation import segment_index

    r = read_raster(args.ortho, parse_bands(args.bands))
    if args.labels:
        labels, source = pmap.mask_canopy(read_raster(args.labels)), f"{args.ortho} with labels {args.labels}"
    else:
        labels, source = segment_index(r), f"{args.ortho} with ndvi-otsu pseudo-labels"
    info = train(r, labels, args.out, steps=args.steps, tile=args.tile, seed=args.seed, source=source,
                 threads=args.threads)
    print(f"U-Net: {info['parameters']} parameters, loss {info['loss_first']:.3f} -> {info['loss_last']:.3f} "
          f"over {args.steps} steps; model: {args.out}")
    return 0


def cmd_synth_orchard(args: argparse.Namespace) -> int:
    import rasterio

    from mission.maps.orchard import synth_orthomosaic

    bands, mask, profile, _ = synth_orthomosaic(args.size, args.pixel, args.heading, args.origin, args.crs, args.seed)
    with rasterio.open(args.out, "w", **profile) as ds:
        ds.write(bands)
        for i, name in enumerate(("Blue", "Green", "Red", "RedEdge", "NIR"), 1):
            ds.set_band_description(i, name)
    mask_out = Path(args.mask_out) if args.mask_out else Path(args.out).with_name(Path(args.out).stem + "_mask.tif")
    with rasterio.open(mask_out, "w", **dict(profile, count=1, dtype="uint8", nodata=255)) as ds:
        ds.write(mask, 1)
    print(f"orthomosaic: {args.out} ({profile['width']} x {profile['height']} px, bands B,G,R,RE,NIR, "
          f"{profile['crs']}); canopy mask: {mask_out}")
    return 0


def map_commands(sub: argparse._SubParsersAction) -> None:
    """Add the map commands to the command line's subparsers."""
    p = sub.add_parser("priority-map", help="priority map (field frame GeoTIFF) from an orthomosaic or a mask")
    p.add_argument("ortho", nargs="?", help="multispectral orthomosaic GeoTIFF")
    p.add_argument("--bands", default="B,G,R,RE,NIR",
                   help="every band of the file, in order: B, G, R, RE, NIR (or N), A for alpha")
    p.add_argument("--segmenter", choices=["ndvi-otsu", "unet"], default="ndvi-otsu",
                   help="ndvi-otsu: the --index with Otsu's threshold")
    p.add_argument("--index", choices=["ndvi", "ndre", "exg", "vari", "gli"], default="ndvi",
                   help="ndvi/ndre need R/RE and NIR; exg, vari, gli work on RGB cameras")
    p.add_argument("--nodata", type=float, help="a value marking nodata in every band (0: black borders)")
    p.add_argument("--mask", help="canopy mask GeoTIFF (0 ground, 1 canopy, nodata): skips segmentation")
    p.add_argument("--model", help="ONNX U-Net for --segmenter unet")
    p.add_argument("--closing-m", type=positive_or_zero_arg, default=0.0875,
                   help="closing radius, m (seed: 5 px of 1.75 cm)")
    p.add_argument("--opening-m", type=positive_or_zero_arg, default=0.175, help="opening radius, m (seed: 10 px)")
    p.add_argument("--average-m", type=positive_or_zero_arg, default=0.175, help="averaging filter radius, m")
    p.add_argument("--cell", type=float, default=0.3, help="output cell, m (the mission's ground cell)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_priority_map)

    p = sub.add_parser("train-segmenter", help="train the U-Net canopy segmenter (needs the [unet] extra)")
    p.add_argument("ortho")
    p.add_argument("--bands", default="B,G,R,RE,NIR")
    p.add_argument("--labels", help="canopy mask GeoTIFF as labels (default: ndvi-otsu pseudo-labels)")
    p.add_argument("--steps", type=positive_int, default=300)
    p.add_argument("--tile", type=positive_int, default=64, help="training tile, px (a multiple of 4)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads for training (default: every core)")
    p.add_argument("--out", required=True, help="the ONNX model to write")
    p.set_defaults(func=cmd_train_segmenter)

    p = sub.add_parser("synth-orchard", help="synthetic multispectral orthomosaic of an orchard and its canopy mask")
    p.add_argument("--out", required=True)
    p.add_argument("--mask-out")
    p.add_argument("--size", type=size_arg, default=(30.0, 40.0), help="W,H of the field in m (rows along H)")
    p.add_argument("--pixel", type=positive_arg, default=0.05, help="m")
    p.add_argument("--heading", type=finite_arg, default=0.0, help="bearing of the rows, degrees")
    p.add_argument("--origin", type=latlon_arg, default=(44.590556, 7.491667), help="LAT,LON of the field corner")
    p.add_argument("--crs", default="utm", help="utm or EPSG:4326")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.set_defaults(func=cmd_synth_orchard)
