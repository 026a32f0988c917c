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
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="with --noise: the setting's seed (default: the catalog's noise seed from a catalog source, else 0)",
    )
    return p


def _built(cat, source: str, store_index: int, scene, noise: str):
    """(detections, identities) of ``scene`` under ``noise`` as the catalog's cache holds them (what a model
    trained or evaluated on the setting got), or None when the catalog does not declare the setting or its
    cache has not built it for this scene. A detection setting's table stores each noisy row's source row,
    position, identity and label flag, not its box: the boxes are recomputed (the build's function, the
    catalog's seed and hooks) and every stored column is checked against them."""
    import numpy as np
    import polars as pl

    from lyftprep.errors import CacheError, CatalogError
    from lyftprep.tracking.composition import run_setting
    from lyftprep.tracking.perception import Detections
    from lyftprep.tracking.settings import Identities

    try:
        setting = cat.config.setting(noise)
        table = cat.tracks(source, noise)
    except (CatalogError, CacheError, FileNotFoundError):
        return None
    if setting.kind != "detection":
        lo = scene.agent_row0
        rows = table.filter((pl.col("agent_row") >= lo) & (pl.col("agent_row") < lo + scene.n_agents))
        if rows.height != scene.n_agents:  # the scene is not in the built shards (excluded, quarantined)
            return None
        rows = rows.sort("agent_row")
        ident = Identities(rows["track_id"].to_numpy(), rows["confirmed"].to_numpy().astype(bool), {})
        return Detections.of(scene), ident
    rows = table.filter((pl.col("store_index") == store_index) & (pl.col("scene_index") == scene.scene_index))
    if rows.height == 0 and scene.n_agents:
        return None
    det, ident = run_setting(scene, setting)
    src = det.source_row
    want = {
        "agent_row": np.where(src >= 0, src + scene.agent_row0, -1),
        "track_id": ident.track_id,
        "confirmed": ident.confirmed,
        "x_m": det.scene.centroid_m[:, 0],
        "y_m": det.scene.centroid_m[:, 1],
        "label_pass": det.scene.label_pass(setting.identity.label_threshold),
    }
    for col, values in want.items():
        got = rows[col].to_numpy()
        if got.shape != values.shape or not np.array_equal(got, values):
            raise BadInputError(
                f"catalog '{cat.path}', source '{source}', scene {scene.scene_index}",
                f"the cache's built '{noise}' differs from the setting recomputed here (column {col!r}): the cache "
                f"was built by another lyftprep; rebuild it (`{cat.config.command(noise=[noise], sources=[source])}`)",
            )
    built = Identities(rows["track_id"].to_numpy(), rows["confirmed"].to_numpy().astype(bool), ident.stats)
    return det, built


def _noise_views(args: argparse.Namespace, scene):
    """(detections, identities, where they come from) of ``scene`` under ``--noise``: a catalog source's built
    setting when its cache has it, else computed here."""
    from lyftprep.tracking.composition import Composition, run_composition
    from lyftprep.tracking.perception import Detections, is_detection_noise
    from lyftprep.tracking.settings import NoiseSetting, assign_identities

    cat = getattr(args, "_catalog", None)
    if cat is not None and args.seed in (None, cat.config.noise_seed):
        got = _built(cat, args._source, args._store_index, scene, args.noise)
        if got is not None:
            return *got, f"read from the built cache ({cat.cache})"
    seed = args.seed if args.seed is not None else cat.config.noise_seed if cat is not None else 0
    hooks = cat.config.noise_hooks if cat is not None else None
    if is_detection_noise(args.noise):
        det, ident = run_composition(scene, Composition.parse(args.noise, seed=seed, hooks=hooks))
    else:
        det = Detections.of(scene)
        ident = assign_identities(scene, NoiseSetting.parse(args.noise, seed=seed))
    return det, ident, f"computed here (seed {seed}; not built in a catalog's cache)"


def _run_noise(args: argparse.Namespace, store, scene) -> int:
    """``--noise``: the side-by-side view of ``scene`` under a setting (one frame, or ``--animate``)."""
    import sys

    from lyftprep.render import write_png
    from lyftprep.render_tracks import render_tracking_frame, tracking_marks, write_gif

    det, ident, origin = _noise_views(args, scene)
    print(f"{args.noise}: {origin}", file=sys.stderr)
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
        args._catalog, args._source, args._store_index = cat, source.name, 0  # --noise: its built setting, if any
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
