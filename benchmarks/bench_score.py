#!/usr/bin/env python
"""``lyftprep score`` beside l5kit 1.5.0's ``compute_metrics_csv`` on the same two CSVs (issue 22).

Writes a ground truth and a 3-mode prediction CSV for ``--agents`` agents × 50 steps (offsets drawn with a fixed
seed; 20 % of the agents lose their last steps, as in chopped sets), then runs, each in its own process, timed
from outside and with its peak RSS from ``getrusage``: ``lyftprep score GT PRED`` and a small l5kit script that
calls ``compute_metrics_csv`` with the same eight metrics (in the l5kit venv, ``--l5kit-python``). Both print
their metrics; the script checks they agree to 1e-6 relative before printing times and the ratio.

    .venv/bin/python benchmarks/bench_score.py --agents 100000 --l5kit-python /work/l5kit-venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

L5KIT_SCRIPT = """
import json, sys
import numpy as np
np.int = int; np.bool = bool; np.float = float
from l5kit.evaluation import compute_metrics_csv
from l5kit.evaluation import metrics as m
names = ["neg_multi_log_likelihood", "time_displace", "average_displacement_error_oracle",
         "average_displacement_error_mean", "final_displacement_error_oracle", "final_displacement_error_mean",
         "prob_true_mode", "rmse"]
got = compute_metrics_csv(sys.argv[1], sys.argv[2], [getattr(m, n) for n in names])
print(json.dumps({"metrics": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in got.items()}}))
import resource
print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
"""


def make_inputs(folder: Path, agents: int, steps: int = 50, seed: int = 0) -> tuple[Path, Path]:
    from lyftprep.evaluation.csv import GroundTruth, write_gt_csv, write_pred_csv

    rng = np.random.default_rng(seed)
    gt_xy = np.cumsum(rng.normal(0.0, 0.5, size=(agents, steps, 2)), axis=1)
    avails = np.ones((agents, steps), dtype=bool)
    cut = rng.random(agents) < 0.2
    avails[cut] = np.arange(steps)[None, :] < rng.integers(10, steps, size=int(cut.sum()))[:, None]
    gt_xy[~avails] = 0.0
    ts = 1_600_000_000_000_000_000 + (np.arange(agents) // 50) * 100_000_000
    tid = np.arange(agents) % 50 + 1
    gt = GroundTruth(ts, tid, gt_xy, avails)
    write_gt_csv(folder / "gt.csv", gt)
    pred = gt_xy[:, None] + np.cumsum(rng.normal(0.0, 0.3, size=(agents, 3, steps, 2)), axis=2)
    confs = rng.dirichlet(np.ones(3), size=agents)
    order = rng.permutation(agents)
    write_pred_csv(folder / "pred.csv", ts[order], tid[order], pred[order], confs[order])
    return folder / "gt.csv", folder / "pred.csv"


def run_timed(cmd: list[str]) -> tuple[float, float, dict]:
    """Wall seconds, peak RSS (MiB) and the JSON the command printed."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[:3]} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    peak_kb = [int(line.split()[1]) for line in proc.stderr.splitlines() if line.startswith("PEAK_KB")]
    return wall, peak_kb[-1] / 1024.0, json.loads(proc.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=100_000)
    ap.add_argument("--l5kit-python", default=os.environ.get("L5KIT_PY", "/work/l5kit-venv/bin/python"))
    ap.add_argument("--json", "--out", dest="json", help="also write the results here (benchmarks.run passes --out)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        # the inputs are made in a child too: Linux children start with their parent's peak RSS (getrusage
        # ru_maxrss survives fork and exec), so this process must stay small for the two peaks to mean anything
        t0 = time.perf_counter()
        make = (
            "import pathlib; from benchmarks.bench_score import make_inputs; "
            f"make_inputs(pathlib.Path({tmp!r}), {args.agents})"
        )
        subprocess.run([sys.executable, "-c", make], check=True, cwd=Path(__file__).resolve().parents[1])
        gt, pred = folder / "gt.csv", folder / "pred.csv"
        write_s = time.perf_counter() - t0
        ours_s, ours_mb, ours = run_timed([sys.executable, "-c", LYFTPREP_SCRIPT, "score", str(gt), str(pred)])
        l5_s, l5_mb, theirs = run_timed([args.l5kit_python, "-c", L5KIT_SCRIPT, str(gt), str(pred)])
        sizes = {p.name: p.stat().st_size / 2**20 for p in (gt, pred)}
    for name, value in theirs["metrics"].items():
        np.testing.assert_allclose(ours["metrics"][name], value, rtol=1e-6, err_msg=name)
    result = {
        "agents": args.agents,
        "modes": 3,
        "steps": 50,
        "csv_mib": sizes,
        "write_both_csvs_s": write_s,
        "lyftprep_score_s": ours_s,
        "lyftprep_peak_mib": ours_mb,
        "l5kit_compute_metrics_csv_s": l5_s,
        "l5kit_peak_mib": l5_mb,
        "speedup": l5_s / ours_s,
        "metrics_agree_1e-6": True,
    }
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


# `lyftprep score` in-process in a fresh interpreter, reporting its own peak RSS (getrusage of the parent's
# children would mix both runs)
LYFTPREP_SCRIPT = """
import resource, sys
from lyftprep.cli import main
try:
    rc = main(sys.argv[1:])
finally:
    print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
sys.exit(rc)
"""

if __name__ == "__main__":
    sys.exit(main())
