"""``lyftprep chop``: cut a store at N frames per scene and write l5kit's evaluation files (mask.npz, gt.csv)."""

from __future__ import annotations

import argparse
import time

from lyftprep.errors import BadInputError


def add_parser(subparsers) -> argparse.ArgumentParser:
    from lyftprep import evaluation as chop

    p = subparsers.add_parser(
        "chop",
        help="chop a store at N frames per scene, with l5kit's mask.npz and gt.csv",
        description=(
            "What l5kit's create_chopped_dataset writes, without l5kit: OUT/<store name> (every scene cut to its "
            "first N frames), OUT/mask.npz (the agents of frame N-1 to predict: l5kit's agents mask of the unchopped "
            "store, then at least --min-future valid future frames) and OUT/gt.csv (their future, world-frame "
            "offsets). Defaults are the Lyft competition's (validate_chopped_100)."
        ),
    )
    p.add_argument("store", metavar="STORE", help="the l5kit-format zarr store to chop")
    p.add_argument("--frames", type=int, default=chop.FRAMES_TO_COPY, metavar="N", help="frames kept per scene")
    p.add_argument("--gt-frames", type=int, default=chop.GT_FRAMES, metavar="T", help="future steps in gt.csv")
    p.add_argument(
        "--min-future", type=int, default=chop.MIN_FUTURE_FRAMES, metavar="K", help="valid future frames an agent needs"
    )
    p.add_argument("--threshold", type=float, default=chop.THRESHOLD, help="label-probability threshold (l5kit's 0.5)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: <parent>/<stem>_chopped_<N>, as l5kit)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.evaluation.chop import chop_store

    for opt, value, low in (
        ("--frames", args.frames, 1),
        ("--gt-frames", args.gt_frames, 1),
        ("--min-future", args.min_future, 0),
    ):
        if value < low:
            raise BadInputError(f"option {opt}", f"must be at least {low} (got {value})")
    if not 0.0 <= args.threshold < 1.0:
        raise BadInputError("option --threshold", f"must be in [0, 1) (got {args.threshold})")
    t0 = time.perf_counter()
    try:
        r = chop_store(
            args.store, args.out, args.frames, args.gt_frames, args.min_future, args.threshold, args.overwrite
        )
    except FileExistsError as exc:
        raise BadInputError("option --out", f"{exc}") from None
    print(
        f"chopped {r.n_scenes} scenes at {args.frames} frames in {time.perf_counter() - t0:.1f} s: "
        f"{r.n_agents} agent rows, {r.n_masked} to predict"
    )
    for what, path in (("store", r.store), ("mask", r.mask), ("gt", r.gt)):
        print(f"  {what:<5} {path}")
    return 0
