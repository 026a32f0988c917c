"""``lyftprep inspect STORE``: validate an l5kit-format store and print a summary of its contents."""

from __future__ import annotations

import argparse
import json

from lyftprep.errors import BadInputError
from lyftprep.labels import DEFAULT_FILTER_THRESHOLD


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "inspect",
        help="validate an l5kit-format store and summarise it",
        description=(
            "Validate an l5kit-format zarr store (intervals, dtypes, values; exit code 2 with a message naming "
            "the array, scene and frame at fault) and print: scenes, frames, agents, traffic-light faces, agents "
            "per frame, label histogram (arg max and rows passing the label filter), speeds from centroid "
            "differences, extents per class, nearest-neighbour distances among passing agents, track lengths, "
            "jitter and yaw statistics."
        ),
    )
    p.add_argument("store", metavar="STORE", help="path or fsspec URL of the zarr store")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument(
        "--threshold",
        type=float,
        default=DEFAULT_FILTER_THRESHOLD,
        help=f"label filter threshold (default {DEFAULT_FILTER_THRESHOLD})",
    )
    p.add_argument("--max-scenes", type=int, default=None, metavar="N", help="summarise only the first N scenes")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.inspect import format_summary, summarize
    from lyftprep.io import open_store
    from lyftprep.io.store_validation import validate_store

    if args.max_scenes is not None and args.max_scenes < 1:
        raise BadInputError("option --max-scenes", f"must be at least 1 (got {args.max_scenes})")
    if not 0.0 <= args.threshold < 1.0:
        raise BadInputError("option --threshold", f"must be in [0, 1) (got {args.threshold})")
    store = open_store(args.store)
    validate_store(store)
    n = store.n_scenes if args.max_scenes is None else min(args.max_scenes, store.n_scenes)
    scenes = [store.read_scene(i, validate=False) for i in range(n)]
    summary = summarize(scenes, threshold=args.threshold)
    summary["store"] = str(args.store)
    summary["store_scenes"] = store.n_scenes
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        title = f"{args.store}: valid l5kit store"
        if n < store.n_scenes:
            title += f" (summary of the first {n} of {store.n_scenes} scenes)"
        print(format_summary(summary, title=title))
    return 0
