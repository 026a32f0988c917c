#!/usr/bin/env python
"""Write prediction CSVs with l5kit 1.5.0's ``write_pred_csv`` and score them with its ``compute_metrics_csv``.

Run with the l5kit reference venv's python (``benchmarks/l5kit_venv.sh``), never with lyftprep's venv:

    $L5KIT_PY tests/golden/make_l5kit_metrics.py tests/golden/l5kit_metrics

The ground truths are the committed l5kit chopped sets' ``gt.csv`` (tests/golden/l5kit_chop; they have unavailable
steps, the last step included). Each case draws predictions around the ground truth with a fixed seed (single-mode,
two modes padded to three, three modes with a zero-confidence mode, far-off predictions that need the log-sum-exp
guard), in a shuffled row order (the join is on track_id + timestamp), writes ``<case>.csv`` with
``write_pred_csv`` and stores every metric of ``compute_metrics_csv`` in ``values.json``. This script only imports
and calls l5kit; it contains no l5kit code.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

np.int = int  # type: ignore[attr-defined]  # noqa: NPY001
np.bool = bool  # type: ignore[attr-defined]
np.float = float  # type: ignore[attr-defined]  # noqa: NPY001

import l5kit  # noqa: E402
from l5kit.evaluation import compute_metrics_csv, read_gt_csv, write_pred_csv  # noqa: E402
from l5kit.evaluation.metrics import (  # noqa: E402
    average_displacement_error_mean,
    average_displacement_error_oracle,
    final_displacement_error_mean,
    final_displacement_error_oracle,
    neg_multi_log_likelihood,
    prob_true_mode,
    rmse,
    time_displace,
)

CHOP = Path(__file__).resolve().parent / "l5kit_chop"
GTS = {"real3": CHOP / "real3/validate_chopped_100/gt.csv", "synth4": CHOP / "synth4/scenes_chopped_100/gt.csv"}
METRICS = [
    neg_multi_log_likelihood,
    time_displace,
    average_displacement_error_oracle,
    average_displacement_error_mean,
    final_displacement_error_oracle,
    final_displacement_error_mean,
    prob_true_mode,
    rmse,
]
# case: (ground truth, modes, noise scale in m per step, seed, zero-confidence mode)
CASES = {
    "real3_single": ("real3", 1, 0.05, 1, False),
    "real3_two_modes": ("real3", 2, 0.1, 2, False),
    "real3_three_modes_zero_conf": ("real3", 3, 0.1, 3, True),
    "synth4_three_modes_far": ("synth4", 3, 2.0, 4, False),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    values = {"l5kit": l5kit.__version__, "numpy": np.__version__, "cases": {}}
    for case, (which, modes, noise, seed, zero_conf) in CASES.items():
        rows = list(read_gt_csv(str(GTS[which])))
        rng = np.random.RandomState(seed)
        order = rng.permutation(len(rows))
        gt = np.stack([rows[i]["coord"] for i in order])
        ts = np.array([int(rows[i]["timestamp"]) for i in order])
        tid = np.array([int(rows[i]["track_id"]) for i in order])
        walk = np.cumsum(rng.normal(0.0, noise, size=(len(rows), modes, *gt.shape[1:])), axis=2)
        coords = gt[:, None] + walk
        if modes == 1:
            write_pred_csv(str(out / f"{case}.csv"), ts, tid, coords[:, 0])
        else:
            confs = rng.dirichlet(np.ones(modes), size=len(rows))
            if zero_conf:
                confs[::2, -1] = 0.0
                confs /= confs.sum(axis=1, keepdims=True)
            write_pred_csv(str(out / f"{case}.csv"), ts, tid, coords, confs)
        got = compute_metrics_csv(str(GTS[which]), str(out / f"{case}.csv"), METRICS)
        values["cases"][case] = {
            "gt": str(GTS[which].relative_to(CHOP.parent)),
            "metrics": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in got.items()},
        }
    (out / "values.json").write_text(json.dumps(values, indent=1) + "\n")
    predicted = out / "predict" / "pred.csv"  # written by `lyftprep predict` (see the README): l5kit scores it
    if predicted.exists():
        got = compute_metrics_csv(str(GTS["real3"]), str(predicted), METRICS)
        doc = {
            "l5kit": l5kit.__version__,
            "gt": str(GTS["real3"].relative_to(CHOP.parent)),
            "metrics": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in got.items()},
        }
        (out / "predict" / "values.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {len(CASES)} cases into {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
