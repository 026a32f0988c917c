"""``lyftprep inspect STORE``: validate an l5kit-format store and print a summary of its contents."""

from __future__ import annotations

import argparse
import json
import sys

from lyftprep.errors import BadInputError, location
from lyftprep.labels import DEFAULT_FILTER_THRESHOLD


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "inspect",
        help="validate an l5kit-format store and summarise it",
        description=(
            "Validate an l5kit-format zarr store, one scene at a time (intervals, dtypes, values; a BAD SCENE line "
            "naming the array, scene, frame and row of each bad scene, then exit code 2) and print: scenes, "
            "frames, agents, traffic-light faces, agents per frame, label histogram (arg max and rows passing the "
            "label filter), speeds from centroid "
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
    p.add_argument(
        "--max-scenes", type=int, default=None, metavar="N", help="validate and summarise only the first N scenes"
    )
    p.add_argument(
        "--summary-scenes",
        type=int,
        default=SUMMARY_SCENES,
        metavar="K",
        help=f"summarise at most K scenes, evenly spaced (default {SUMMARY_SCENES}; every scene is validated): what "
        "bounds memory on a store of any length",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


SUMMARY_SCENES = 100  # ~20k agent rows each in the real data: a few hundred MB of statistics at most


def summary_picks(n: int, k: int) -> set[int]:
    """``k`` scene indices evenly spread over ``range(n)`` (all of them when ``n <= k``), first and last included."""
    import numpy as np

    if n <= k:
        return set(range(n))
    return {int(i) for i in np.linspace(0, n - 1, k).round()}


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from lyftprep.errors import StoreError
    from lyftprep.inspect import format_summary, summarize
    from lyftprep.io import open_store
    from lyftprep.io.store_validation import check_structure, iter_scenes

    for opt, value in (("--max-scenes", args.max_scenes), ("--summary-scenes", args.summary_scenes)):
        if value is not None and value < 1:
            raise BadInputError(f"option {opt}", f"must be at least 1 (got {value})")
    if not 0.0 <= args.threshold < 1.0:
        raise BadInputError("option --threshold", f"must be in [0, 1) (got {args.threshold})")
    store = open_store(args.store)
    for w in store.warnings:
        print(f"warning: {w}", file=sys.stderr)
    n = store.n_scenes if args.max_scenes is None else min(args.max_scenes, store.n_scenes)
    check_structure(store, n)
    picks = summary_picks(n, args.summary_scenes)
    kept, bad = [], []
    bar = tqdm(total=n, desc="scenes", unit="scene", disable=args.no_progress, file=sys.stderr)
    for s, scene, error in iter_scenes(store, n):  # one scene at a time: only the summary's are kept
        if error is not None:
            bad.append(error)
            bar.write(f"BAD SCENE {error}", file=sys.stdout)
        elif s in picks:
            kept.append(scene)
        bar.update(1)
    bar.close()
    if bad:
        raise StoreError(
            location(store=str(args.store)),
            f"{len(bad)} bad scene(s) of {n} validated (listed above; the first: scene {bad[0].scene}); "
            "`lyftprep build` leaves them out and lists them (quarantine), `lyftprep build --strict` refuses",
        )
    summary = summarize(kept, threshold=args.threshold)
    summary["store"] = str(args.store)
    summary["store_scenes"] = store.n_scenes
    summary["validated_scenes"] = n
    summary["warnings"] = list(store.warnings)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        title = f"{args.store}: valid l5kit store"
        if n < store.n_scenes:
            title += f" (the first {n} of {store.n_scenes} scenes validated)"
        if len(kept) < n:
            title += f" (summary of {len(kept)} evenly spaced of the {n} scenes validated)"
        print(format_summary(summary, title=title))
    return 0
