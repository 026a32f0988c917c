"""``lyftprep synth``: write a synthetic Lyft-style dataset (scenes.zarr, semantic_map.pb, meta.json)."""

from __future__ import annotations

import argparse
import time

from lyftprep.errors import BadInputError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="write a synthetic Lyft-style dataset",
        description=(
            "Simulate a city (multi-lane roads, signalised intersections, crosswalks), its traffic, cyclists and "
            "pedestrians, and what a perception stack reports about it; write DIR/scenes.zarr (l5kit format), "
            "DIR/semantic_map.pb (Lyft road-network schema) and DIR/meta.json. Deterministic for a seed; scene k "
            "is the same whatever --scenes is. Existing files of those names in DIR are replaced."
        ),
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument("--scenes", type=int, default=8, metavar="N", help="number of scenes (default 8)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--frames", type=int, default=248, metavar="F", help="frames per scene at 10 Hz (default 248)")
    p.add_argument(
        "--density",
        type=float,
        default=1.0,
        metavar="D",
        help="scales vehicles, parked cars and pedestrians (default 1.0; 2 gives clearly denser scenes)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="W",
        help="processes simulating scenes in parallel (default: one per CPU, up to 8, for 4+ scenes); "
        "the output is the same for any W",
    )
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.synth import generate_dataset

    if args.scenes < 1:
        raise BadInputError("option --scenes", f"must be at least 1 (got {args.scenes})")
    if args.frames < 2:
        raise BadInputError("option --frames", f"must be at least 2 (got {args.frames})")
    if not args.density > 0:
        raise BadInputError("option --density", f"must be positive (got {args.density})")
    if args.seed < 0:
        raise BadInputError("option --seed", f"must be non-negative (got {args.seed})")
    if args.workers is not None and args.workers < 1:
        raise BadInputError("option --workers", f"must be at least 1 (got {args.workers})")
    t0 = time.perf_counter()
    paths = generate_dataset(
        args.out,
        n_scenes=args.scenes,
        seed=args.seed,
        n_frames=args.frames,
        density=args.density,
        workers=args.workers,
    )
    dt = time.perf_counter() - t0
    print(
        f"wrote {args.scenes} scenes x {args.frames} frames (seed {args.seed}, density {args.density:g}) in {dt:.1f} s"
    )
    for key in ("scenes", "map", "meta"):
        print(f"  {key:<6} {paths[key]}")
    return 0
