#!/usr/bin/env python
"""``lyftprep score`` beside l5kit 1.5.0's ``compute_metrics_csv`` on the same two CSVs (issue 22).

Writes a ground truth and a 3-mode prediction CSV for ``--agents`` agents × 50 steps (offsets drawn with a fixed
seed; 20 % of the agents lose their last steps, as in chopped sets), then runs, each in its own process, timed
from outside and with its peak RSS from ``getrusage``: ``lyftprep score GT PRED`` and a small l5kit script that
calls ``compute_metrics_csv`` with the same eight metrics (in the l5kit venv, ``--l5kit-python``; by default the
one ``benchmarks.find_l5kit_python`` finds, as ``benchmarks.run`` passes it). Both print their metrics; the
script checks they agree to 1e-6 relative before it reports. ``--rounds`` alternating rounds (l5kit, then
lyftprep, on the same two files): the speed-up is one per round, reported as its median and spread. Prints
Markdown; ``--out`` writes the numbers as JSON.

    .venv/bin/python benchmarks/bench_score.py --agents 100000 [--rounds 3] [--out result.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`) importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

import benchmarks  # its import sets the BLAS thread variables the children inherit
from benchmarks import goals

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
    ap.add_argument("--rounds", type=int, default=3, help="alternating l5kit / lyftprep rounds")
    found = os.environ.get("L5KIT_PYTHON") or benchmarks.find_l5kit_python()
    ap.add_argument("--l5kit-python", default=str(found) if found else None, help="the l5kit venv's python")
    ap.add_argument("--json", "--out", dest="json", help="also write the results here (benchmarks.run passes --out)")
    args = ap.parse_args()
    if not args.l5kit_python:
        raise SystemExit(f"error: {benchmarks.l5kit_missing_message()} (or pass --l5kit-python)")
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
        runs: dict[str, list] = {"l5kit": [], "lyftprep": []}
        for _ in range(args.rounds):
            l5_s, l5_mb, theirs = run_timed([args.l5kit_python, "-c", L5KIT_SCRIPT, str(gt), str(pred)])
            ours_s, ours_mb, ours = run_timed([sys.executable, "-c", LYFTPREP_SCRIPT, "score", str(gt), str(pred)])
            for name, value in theirs["metrics"].items():
                np.testing.assert_allclose(ours["metrics"][name], value, rtol=1e-6, err_msg=name)
            runs["l5kit"].append({"wall_s": l5_s, "peak_mib": l5_mb})
            runs["lyftprep"].append({"wall_s": ours_s, "peak_mib": ours_mb})
        sizes = {p.name: p.stat().st_size / 2**20 for p in (gt, pred)}
    speedups = [a["wall_s"] / b["wall_s"] for a, b in zip(runs["l5kit"], runs["lyftprep"])]
    memory = [b["peak_mib"] / a["peak_mib"] for a, b in zip(runs["l5kit"], runs["lyftprep"])]
    result = {
        "agents": args.agents,
        "modes": 3,
        "steps": 50,
        "rounds": args.rounds,
        "csv_mib": sizes,
        "write_both_csvs_s": write_s,
        "runs": runs,
        "lyftprep_score_s": statistics.median(r["wall_s"] for r in runs["lyftprep"]),
        "lyftprep_peak_mib": max(r["peak_mib"] for r in runs["lyftprep"]),
        "l5kit_compute_metrics_csv_s": statistics.median(r["wall_s"] for r in runs["l5kit"]),
        "l5kit_peak_mib": max(r["peak_mib"] for r in runs["l5kit"]),
        "speedup": statistics.median(speedups),
        "speedup_spread": goals.spread(speedups),
        "peak_ratio_spread": goals.spread(memory),
        "metrics_agree_1e-6": True,
    }
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def _cell(s: dict, fmt: str = "{:.1f}") -> str:
    mid = fmt.format(s["median"]) + "×"
    return mid if s["n"] == 1 else f"{mid} ({fmt.format(s['min'])}–{fmt.format(s['max'])}, {s['n']} rounds)"


def markdown(r: dict) -> str:
    """The section: both tools' wall time and peak RSS, and the ratio per round (median, min–max)."""
    sizes = ", ".join(f"{k} {v:.0f} MiB" for k, v in r["csv_mib"].items())
    l5, ours = r["runs"]["l5kit"], r["runs"]["lyftprep"]
    walls = {k: [x["wall_s"] for x in v] for k, v in r["runs"].items()}
    return "\n".join(
        [
            f"One ground truth and one prediction CSV in l5kit's layouts: {r['agents']:,} agents × {r['modes']} "
            f"modes × {r['steps']} steps ({sizes}; 20 % of the agents lose their last steps, the prediction rows "
            "shuffled). "
            f"{r['rounds']} alternating rounds, each tool in a fresh process of its own, timed from outside (start-up "
            "and imports included), peak RSS from the process's own `getrusage`; l5kit 1.5.0 in its venv with the same "
            "eight metrics; every metric agrees to 1e-6 relative in every round.",
            "",
            f"| {r['agents']:,} agents | wall s per round | median | peak RSS MiB (max) |",
            "|---|---|---:|---:|",
            f"| l5kit 1.5.0 `compute_metrics_csv` | {', '.join(f'{w:.1f}' for w in walls['l5kit'])} | "
            f"{statistics.median(walls['l5kit']):.1f} | {max(x['peak_mib'] for x in l5):.0f} |",
            f"| `lyftprep score` | {', '.join(f'{w:.1f}' for w in walls['lyftprep'])} | "
            f"{statistics.median(walls['lyftprep']):.1f} | {max(x['peak_mib'] for x in ours):.0f} |",
            f"| l5kit ÷ lyftprep, per round | **{_cell(r['speedup_spread'])} faster** | | "
            f"{_cell(r['peak_ratio_spread'], '{:.2f}')} the memory |",
        ]
    )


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
