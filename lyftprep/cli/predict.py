"""``lyftprep predict``: a trained model's predictions for a source's agents, as l5kit's prediction CSV."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_noise_option, add_shared_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "predict",
        help="write l5kit's prediction CSV for a source's masked (or scored) agents",
        description=(
            "Run CKPT on SOURCE and write l5kit's prediction CSV (timestamp,track_id,conf_0..conf_2,coord_x00,...): "
            "world-frame offsets from each agent's present centroid, one mode of confidence 1. A source with a "
            "mask: (a chopped set, the test set) gets a row for every masked agent and none other; agents sharing "
            "an output cell get their cell's prediction, agents outside the raster zero offsets (both counted; "
            "pipelines/PROTOCOL.md). Without a mask: every agent the protocol scores. Score it with "
            "'lyftprep score GT.csv PRED.csv'."
        ),
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a run's last.pt (or its run folder)")
    p.add_argument("--source", default=None, help="catalog source (default: the catalog's only validation source)")
    add_noise_option(p, many=False, help="noise setting of the model's inputs (default none)", default="none")
    p.add_argument("--out", required=True, metavar="PRED.csv", help="the prediction CSV to write")
    add_shared_option(p, "catalog", None, "catalog file (default: the one the model was trained with)")
    add_shared_option(p, "cache", None)
    p.add_argument("--protocol", default="paper", help="without a mask: which agents are scored (paper | available)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--allow-train-source", action="store_true", help="predict on the model's training source all the same"
    )
    return p


def run(args: argparse.Namespace) -> int:
    import os

    from lyftprep.torch.predict import predict
    from lyftprep.torch.train import CHECKPOINT

    ckpt = os.path.join(args.checkpoint, CHECKPOINT) if os.path.isdir(args.checkpoint) else args.checkpoint
    predict(
        ckpt,
        args.out,
        source=args.source,
        noise=args.noise,
        catalog=args.catalog,
        cache=args.cache,
        batch_size=args.batch_size,
        device=args.device,
        protocol=args.protocol,
        allow_train_source=args.allow_train_source,
    )
    return 0
