"""``lyftprep score``: l5kit's metrics of a prediction CSV against a ground-truth CSV (compute_metrics_csv)."""

from __future__ import annotations

import argparse
import json

import numpy as np


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "score",
        help="l5kit's metrics of a prediction CSV against gt.csv",
        description=(
            "Join GT.csv and PRED.csv (l5kit's layouts) on (track_id, timestamp) and print the mean over agents of "
            "neg_multi_log_likelihood, time_displace (per step), average/final_displacement_error_oracle/_mean, "
            "prob_true_mode (per mode) and rmse, as l5kit's compute_metrics_csv computes them. A missing, unknown "
            "or repeated agent is an error (exit code 2). These are not lyftprep's AT/CT/ADE/FDE (PROTOCOL.md)."
        ),
    )
    p.add_argument("gt", metavar="GT.csv", help="ground truth (lyftprep chop or l5kit's gt.csv)")
    p.add_argument("pred", metavar="PRED.csv", help="predictions (lyftprep predict or l5kit's write_pred_csv)")
    p.add_argument("--format", choices=("json", "csv"), default="json", help="output format (default json)")
    return p


def metric_rows(metrics: dict) -> list[tuple[str, float]]:
    """(name, value) per scalar; vectors as ``name[k]`` (time_displace per step, prob_true_mode per mode)."""
    rows: list[tuple[str, float]] = []
    for name, value in metrics.items():
        v = np.asarray(value, dtype=np.float64)
        rows += [(name, float(v))] if v.ndim == 0 else [(f"{name}[{k}]", float(x)) for k, x in enumerate(v)]
    return rows


def run(args: argparse.Namespace) -> int:
    from lyftprep.evaluation.csv import read_gt_csv, read_pred_csv
    from lyftprep.evaluation.metrics import score

    gt, pred = read_gt_csv(args.gt), read_pred_csv(args.pred)
    metrics = score(gt, pred, gt_where=f"ground-truth file '{args.gt}'", pred_where=f"prediction file '{args.pred}'")
    if args.format == "json":
        doc = {
            "gt": args.gt,
            "pred": args.pred,
            "agents": len(gt),
            "metrics": {k: np.asarray(v).tolist() for k, v in metrics.items()},
        }
        print(json.dumps(doc, indent=1))
    else:
        print("metric,value")
        for name, value in metric_rows(metrics):
            print(f"{name},{value!r}")
    return 0
