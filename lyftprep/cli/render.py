"""``lyftprep render``: a PNG of one sample (map crop, agents with fading history, the AV); with ``--noise``, the
ground truth beside a noise setting (a PNG, or an animated GIF with ``--animate``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lyftprep.cli.common import add_shared_option
from lyftprep.errors import BadInputError, location


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "render",
        help="write a PNG of a sample in the study's figure-1 style",
        description=(
            "Render one sample (scene I, frame T) as a PNG: the semantic map crop (white without a map), the "
            "label-filtered agents as boxes with a fading history (older steps fainter and darker) and the AV in its "
            "own colour, 512 x 512 at 0.25 m/px with the AV at the centre heading right. The scene comes from a "
            "catalog source (default: ./catalog.yaml's only source, its map and the cache's map raster) or, with "
            "--store, straight from an l5kit-format store (--map/--meta optional)."
        ),
    )
    add_shared_option(p, "catalog", "catalog.yaml")
    p.add_argument("--source", default=None, help="catalog source (default: the only one)")
    p.add_argument("--store", default=None, help="an l5kit-format zarr store instead of a catalog source")
    p.add_argument("--scene", type=int, default=0, metavar="I", help="scene index in the store (default 0)")
    p.add_argument("--frame", type=int, default=0, metavar="T", help="scene-relative frame (default 0)")
    p.add_argument("--map", dest="map_pb", default=None, metavar="PB", help="semantic_map.pb (optional)")
    p.add_argument("--meta", default=None, metavar="JSON", help="meta.json with world_to_ecef (needed with --map)")
    p.add_argument("--out", default="render.png", help="output PNG path (default render.png)")
    add_shared_option(
        p,
        "cache",
        None,
        "the catalog's cache root (overrides it); with --store: the map raster folder (default: temporary)",
    )
    p.add_argument("--history", type=int, default=11, help="history steps drawn, present included (default 11)")
    # issue 26: seeing a noise setting
    p.add_argument(
        "--noise",
        default=None,
        metavar="SETTING",
        help="draw the ground truth beside this noise setting (any setting name, or a detection-noise composition "
        "such as drop-p0.1+jitter-0.3m+tracker-lyft-10hz): boxes coloured by identity, switches, false and missed "
        "detections marked; a PNG of --frame, or with --animate a GIF",
    )
    p.add_argument("--animate", default=None, metavar="GIF", help="with --noise: write an animated GIF of the scene")
    p.add_argument("--frames", default=None, metavar="A:B", help="with --animate: frames A..B-1 (default: all)")
    p.add_argument("--step", type=int, default=1, help="with --animate: every STEP-th frame (default 1)")
    p.add_argument("--fps", type=float, default=10.0, help="with --animate: frames per second (default 10)")
    p.add_argument("--seed", type=int, default=0, help="with --noise: the setting's seed (default 0)")
    return p


def _run_noise(args: argparse.Namespace, store, scene) -> int:
    """``--noise``: the side-by-side view of ``scene`` under a setting (one frame, or ``--animate``)."""
    from lyftprep.render import write_png
    from lyftprep.render_tracks import render_tracking_frame, tracking_marks, write_gif
    from lyftprep.tracking.composition import Composition, run_composition
    from lyftprep.tracking.perception import Detections, is_detection_noise
    from lyftprep.tracking.settings import NoiseSetting, assign_identities

    if is_detection_noise(args.noise):
        det, ident = run_composition(scene, Composition.parse(args.noise, seed=args.seed))
    else:
        det = Detections.of(scene)
        ident = assign_identities(scene, NoiseSetting.parse(args.noise, seed=args.seed))
    marks = tracking_marks(scene, det, ident)
    if args.animate is None:
        out = write_png(Path(args.out), render_tracking_frame(scene, det, ident, marks, args.frame, args.noise))
        print(out)
        return 0
    lo, hi = 0, scene.n_frames
    if args.frames:
        try:
            a, b = args.frames.split(":")
            lo, hi = int(a or 0), int(b or scene.n_frames)
        except ValueError:
            raise BadInputError("option --frames", f"expected A:B, got {args.frames!r}") from None
    if not (0 <= lo < hi <= scene.n_frames) or args.step < 1:
        raise BadInputError(
            location(store=args.store, scene=args.scene),
            f"--frames {lo}:{hi} / --step {args.step} do not fit the scene's {scene.n_frames} frames",
        )
    frames = [render_tracking_frame(scene, det, ident, marks, f, args.noise) for f in range(lo, hi, args.step)]
    print(write_gif(args.animate, frames, fps=args.fps))
    return 0


def run(args: argparse.Namespace) -> int:
    import tempfile

    from lyftprep.io import open_store
    from lyftprep.render import RenderStyle, raster_from_world_for, render_sample, write_png

    if args.history < 1:
        raise BadInputError("option --history", f"must be at least 1 (got {args.history})")
    if args.store is None:
        from lyftprep.catalog import Catalog
        from lyftprep.pipeline.inputs import resolve_inputs

        cat = Catalog.open(args.catalog, cache=args.cache)
        source = cat.config.source(cat.source_name(args.source))
        inputs = resolve_inputs(cat.fs, source)
        args.store, args.map_pb, args.meta = inputs.store, inputs.map_pb, inputs.meta
        # where `lyftprep build` put the raster (under --cache when given); from a bucket: drawn in a temporary one
        args.cache = None if cat.fs.is_remote else f"{cat.cache}/maps"
    if args.map_pb and not args.meta:
        raise BadInputError("option --map", "needs --meta (the dataset's meta.json with world_to_ecef)")
    store = open_store(args.store)
    scene = store.read_scene(args.scene)
    if not 0 <= args.frame < scene.n_frames:
        raise BadInputError(
            location(store=args.store, scene=args.scene, frame=args.frame),
            f"no such frame (the scene has {scene.n_frames})",
        )
    if args.noise is not None:
        return _run_noise(args, store, scene)
    if args.animate is not None:
        raise BadInputError("option --animate", "needs --noise (the setting to play)")
    style = RenderStyle(history=args.history)
    map_image = None
    if args.map_pb:
        from lyftprep.maps.crop import MapRaster
        from lyftprep.maps.reader import read_meta

        world_to_ecef = read_meta(args.meta)
        with tempfile.TemporaryDirectory() as tmp:
            raster = MapRaster.build_or_open(args.map_pb, world_to_ecef, args.cache or tmp)
            map_image = raster.crop(
                raster_from_world_for(scene, args.frame, style), raster.light_state(scene, args.frame), style.size_px
            ).copy()
    out = write_png(Path(args.out), render_sample(scene, args.frame, map_image, style))
    print(out)
    return 0
