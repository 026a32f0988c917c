"""``lyftprep evaluate``: score a checkpoint (AT, CT, ADE, FDE) per noise setting and subset."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_noise_option, add_shared_option, noise_list
from lyftprep.errors import BadInputError


def _subset(text: str) -> tuple[str, str | None]:
    name, sep, expr = text.partition("=")
    if not name:
        raise argparse.ArgumentTypeError(f"expected NAME or NAME=EXPR, got {text!r}")
    return name, (expr if sep else None)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "evaluate",
        help="score a trained model per noise setting and subset (metrics table as CSV / Markdown)",
        description="Score a checkpoint on a catalog source under noise settings; subsets are agent-index filters. "
        "Default subsets, the study's: all, fast (speed_mps > 3), dense (fast and nn_dist_m < 4), non-dense "
        "(fast and nn_dist_m > 10). Default protocol, the paper's: agents with all H future steps, FDE at step H "
        "(pipelines/PROTOCOL.md). A model is not scored on the source it was trained on unless "
        "--allow-train-source is given.",
    )
    p.add_argument("checkpoint", help="a run's last.pt (or its run folder)")
    add_shared_option(p, "catalog", None, "catalog file (default: the one the model was trained with)")
    add_shared_option(p, "cache", None)
    p.add_argument(
        "--source", default=None, help="catalog source to score on (default: the catalog's only validation source)"
    )
    p.add_argument(
        "--protocol",
        default="paper",
        help="paper (default): agents with all H future steps, FDE at step H; available: any future step, "
        "means over the available steps, FDE at the last one",
    )
    p.add_argument(
        "--allow-train-source", action="store_true", help="score the model on its training source all the same"
    )
    add_noise_option(p, many=True, help="noise settings, or 'all' (default: none); repeatable")
    p.add_argument(
        "--subset",
        nargs="+",
        type=_subset,
        default=None,
        metavar="NAME[=EXPR]",
        help="subsets: a study name (all, fast, dense, non-dense) or NAME=EXPR (an agent-index filter)",
    )
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--dense", action="store_true", help="load dense images instead of the compact form (composed on the device)"
    )
    p.add_argument("--name", default=None, help="model name in the table (default: from the model kind)")
    p.add_argument("--out", default=None, help="write the table as CSV (.csv), JSON (.json) or Markdown (.md)")
    p.add_argument(
        "--per-agent",
        default=None,
        metavar="DIR",
        help="also write every agent (status scored | shared_cell | short_future, errors) as Parquet here",
    )
    return p


def run(args: argparse.Namespace) -> int:
    import os

    from lyftprep.torch.evaluate import STUDY_SUBSETS, evaluate, markdown_table
    from lyftprep.torch.report import write_results
    from lyftprep.torch.train import CHECKPOINT, load_checkpoint, open_catalog

    ckpt = os.path.join(args.checkpoint, CHECKPOINT) if os.path.isdir(args.checkpoint) else args.checkpoint
    subsets = None
    if args.subset:
        subsets = {}
        for name, expr in args.subset:
            if expr is None and name not in STUDY_SUBSETS:
                raise BadInputError(
                    f"--subset {name}", f"not a study subset ({', '.join(STUDY_SUBSETS)}); give NAME=EXPR"
                )
            subsets[name] = STUDY_SUBSETS[name] if expr is None else expr
    noise = noise_list(args.noise, default=["none"])
    if noise == ["all"]:
        state = load_checkpoint(ckpt)
        noise = open_catalog(args.catalog or state["data"]["catalog"], args.cache).noise_settings
    compact = not args.dense  # by default the compact form: the same image, composed on the model's device
    df = evaluate(
        ckpt,
        noise,
        subsets,
        catalog=args.catalog,
        cache=args.cache,
        source=args.source,
        batch_size=args.batch_size,
        workers=args.workers,
        device=args.device,
        compact=compact,
        model_name=args.name,
        per_agent_dir=args.per_agent,
        protocol=args.protocol,
        allow_train_source=args.allow_train_source,
    )
    table = markdown_table(df)
    print(table)
    if args.out:
        write_results(df, args.out)
        print(f"wrote {args.out}")
    _lyft_metrics(args, ckpt, noise)
    return 0


def _lyft_metrics(args: argparse.Namespace, ckpt: str, noise: list[str]) -> None:
    """Where the source has a ground truth (a chopped set): l5kit's metrics, in a table of their own."""
    import os

    from lyftprep.torch.evaluate import evaluate_lyft, markdown_table

    lyft = evaluate_lyft(
        ckpt,
        noise,
        catalog=args.catalog,
        cache=args.cache,
        source=args.source,
        batch_size=args.batch_size,
        device=args.device,
        allow_train_source=args.allow_train_source,
        log=lambda *a: None,
    )
    if lyft is None:
        return
    print("\nLyft metrics (l5kit's protocol: every masked agent, means over all 50 steps; not comparable with the "
          "table above, pipelines/PROTOCOL.md)")  # fmt: skip
    print(markdown_table(lyft))
    if args.out:
        stem, ext = os.path.splitext(args.out)
        path = f"{stem}.lyft{ext}"
        if ext == ".json":
            lyft.write_json(path)
        elif ext == ".md":
            with open(path, "w") as fh:
                fh.write(markdown_table(lyft) + "\n")
        else:
            lyft.write_csv(path)
        print(f"wrote {path}")
