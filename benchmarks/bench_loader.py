#!/usr/bin/env python
"""Loading cost per input form: per core (one process, CPU time) and with one and two workers (lyftprep's
``ShardLoader`` and torch's ``DataLoader``), side by side with l5kit 1.5.0's ``EgoDataset.__getitem__`` on the same
frames of the real scene; and where a sample's time goes.

    .venv/bin/python benchmarks/bench_loader.py [--out result.json] [--cache DIR] [--workers 1 2]
        [--kinds ...] [--passes 3] [--core-passes 9] [--batch-size 4] [--l5kit-python PY] [--no-l5kit] [--no-dataloader]
        [--profile]

Builds a catalog for ``../shared/data/lyft-sample/single_scene.zarr`` (map ``maps/map_a.pb``, ``meta.json``) with
the study's features (512², 0.25 m/px, P = 11, H = 50) and the ``none`` setting into a temporary cache (or
``--cache``), then per input form (track-free, hybrid and track-based, each dense and compact):

- **per core**: ``ShardDataset[i]`` over every sample in a fresh seeded random order per pass, in this process,
  OpenCV, BLAS/OpenMP, torch and zarr at one thread; CPU time (``time.process_time``) per sample, median of
  ``--core-passes`` passes after a warm-up pass, the forms' passes taken in turn, between two l5kit runs. This
  is the issue's measure, and what one loader core delivers.
- **workers**: wall-clock samples/s of full collated passes (the study's batch of 4, seeded random order, workers
  kept between passes, one warm-up pass; median pass) through ``ShardLoader`` and ``DataLoader``.
- **where the time goes** (per core, compact forms): ``ShardDataset[i]`` in a random order with each of the
  reader's steps wrapped in a thread-CPU timer: the map crop (tile window, traffic lights, warp), the labels'
  zstd decode, the other arrays (ranged reads, decodes) with the history, the LSTM states, the box vectors, and
  what is left (records, the sample dict, the tensors).

The l5kit figures come from ``benchmarks/l5kit_baseline.py`` run with l5kit's venv on the same frames (one
thread, frames in order, so its frame cache helps it): ``EgoDataset.__getitem__`` with the box rasterizer (its
default input, no map: the conservative reference) and with ``py_semantic`` (boxes + map: the study's input);
CPU time per sample, the median pass. Prints Markdown; ``--out`` writes JSON, with the targets
(``"targets"``, read by ``benchmarks/run.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`) importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from collections import Counter

import benchmarks  # pins OMP/BLAS threads before numpy is imported
from benchmarks import REPO, SAMPLE_DIR, goals

SAMPLE = SAMPLE_DIR
KINDS = {  # name → (inputs, compact)
    "trackfree dense": ("trackfree", False),
    "trackfree compact": ("trackfree", True),
    "hybrid dense": ("hybrid", False),
    "hybrid compact": ("hybrid", True),
    "trackbased dense": ("trackbased", False),
    "trackbased compact": ("trackbased", True),
}
# Issue 12: ≥ 15× l5kit's box-only sample per core for the track-free and hybrid inputs and the compact
# track-based form, judged on the compact forms (what training and evaluation load); the dense ones are shown.
TARGETS = goals.LOADER_VS_L5KIT  # benchmarks/goals.py holds every goal
ISSUE = 12

CATALOG = """\
version: 1
cache: {cache}
sources:
  real:
    store: {store}
    map: {map}
    meta: {meta}
features:
  raster_size_px: [512, 512]
  pixel_size_m: 0.25
  history_steps: 11
  future_steps: 50
  output_grid: 128
noise:
  settings: [none]
"""


def build_catalog(folder: Path, cache: Path, store: Path, map_pb: Path, meta: Path) -> str:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    path = folder / "catalog.yaml"
    path.write_text(CATALOG.format(cache=cache, store=store, map=map_pb, meta=meta))
    t0 = time.perf_counter()
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *a: None)
    if report.failures:
        raise SystemExit(f"build failed: {report.failures}")
    print(f"catalog built in {time.perf_counter() - t0:.1f} s ({cache})", file=sys.stderr)
    return str(path)


# ---- per core -----------------------------------------------------------------------------------------------
def _orders(n: int, passes: int, seed: int = 0) -> list:
    import numpy as np

    rng = np.random.default_rng(seed)
    return [rng.permutation(n).tolist() for _ in range(passes + 1)]


def per_core_interleaved(datasets: dict, passes: int) -> dict[str, dict]:
    """``ds[i]`` in shuffled order, one process, every pool at one thread: CPU ms per sample of every form, their
    passes taken in turn (pass 1 of each form, then pass 2 of each, …): a slow spell of the shared machine
    (seconds to a minute, ±30 % here) then hits every form alike instead of whichever was being measured, and
    all of them lie between the two l5kit runs."""
    n = len(next(iter(datasets.values())))
    orders = _orders(n, passes)
    per_pass: dict[str, list[float]] = {kind: [] for kind in datasets}
    for p, order in enumerate(orders):
        for kind, ds in datasets.items():
            t0 = time.process_time()
            for i in order:
                ds[i]
            if p:  # the first pass warms up
                per_pass[kind].append((time.process_time() - t0) / len(order) * 1e3)
    out = {}
    for kind, values in per_pass.items():
        ms = statistics.median(values)
        out[kind] = {
            "cpu_ms_per_sample": round(ms, 4),
            "samples_per_s": round(1e3 / ms, 1),
            "passes_ms": [round(x, 4) for x in values],
        }
    return out


PARTS = {  # reader step → what it does (the breakdown's rows)
    "_read_arrays": "shard reads (one open per group file; a ranged read + zstd decode per array)",
    "_map_into": "map crop (tile window, traffic lights, warp)",
    "_label_blocks": "label blocks (cut to the sample's own)",
    "_agents_part": "agents, targets, history (gathers, copies)",
    "agent_states": "LSTM states (hybrid)",
    "_box_vectors": "box vectors (compose; track-based)",
}


def _timed(fn, spent: Counter, label: str):
    def call(*args, **kwargs):
        t0 = time.thread_time_ns()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[label] += time.thread_time_ns() - t0

    return call


def breakdown(ds, passes: int) -> dict:
    """CPU ms per sample of each step of ``ShardDataset[i]``, measured in place (each step of the reader wrapped
    with a thread-CPU timer for the run, so cache effects between steps count where they happen), random order."""
    from lyftprep.shards import samples

    r, spent = ds.reader, Counter()
    orig_states = samples.agent_states
    for name, label in PARTS.items():
        if name == "agent_states":
            samples.agent_states = _timed(orig_states, spent, label)
        else:
            setattr(r, name, _timed(getattr(r, name), spent, label))
    get = _timed(ds.__getitem__, spent, "total")
    try:
        for p, order in enumerate(_orders(len(ds), passes, seed=1)):
            if p == 1:
                spent.clear()  # the first pass warms up
            for i in order:
                get(i)
    finally:
        samples.agent_states = orig_states
        for name in PARTS:
            r.__dict__.pop(name, None)
    per = {k: v / (passes * len(ds)) / 1e6 for k, v in spent.items()}
    total = per.pop("total")
    out = {"total (ShardDataset[i])": round(total, 4)}
    out.update({label: round(per[label], 4) for label in PARTS.values() if label in per})
    out["the rest (records, sample dict, tensors)"] = round(total - sum(per.values()), 4)
    return out


# ---- workers ------------------------------------------------------------------------------------------------
def time_loader(ds, workers: int, batch_size: int, passes: int, kind: str) -> dict:
    """Median wall samples/s of full passes (seeded random order), after one warm-up pass; workers persist."""
    import torch
    from torch.utils.data import DataLoader

    from lyftprep.torch import EpochSampler, collate
    from lyftprep.torch.loader import ShardLoader
    from lyftprep.torch.workers import worker_context, worker_init

    sampler = EpochSampler(len(ds), batch_size=1, shuffle=True, seed=0)
    if kind == "shard":
        loader = ShardLoader(ds, batch_size, sampler, workers=workers)
    else:
        loader = DataLoader(
            ds,
            batch_size=batch_size,
            sampler=sampler,
            collate_fn=collate,
            num_workers=workers,
            persistent_workers=True,
            worker_init_fn=worker_init,
            multiprocessing_context=worker_context(),
            prefetch_factor=4,
        )
    rates, n = [], len(ds)
    for p in range(passes + 1):
        sampler.set_epoch(p)
        t0 = time.perf_counter()
        count = 0
        for batch in loader:
            count += int(batch["agents_mask"].shape[0])
        dt = time.perf_counter() - t0
        assert count == n, (count, n)
        if p:  # pass 0 warms up (worker start, page cache, map tiles)
            rates.append(n / dt)
    if kind == "shard":
        loader.close()
    del loader
    torch.set_num_threads(1)
    return {"samples_per_s": round(statistics.median(rates), 1), "passes": [round(r, 1) for r in rates]}


def loader_columns(workers: list[int], dataloader: bool) -> list[tuple[str, str, int]]:
    """(column name, loader kind, workers) for each worker count: ShardLoader, then DataLoader."""
    cols = [(f"ShardLoader {w}w", "shard", w) for w in workers]
    if dataloader:
        cols += [(f"DataLoader {w}w", "torch", w) for w in workers]
    return cols


# ---- l5kit ---------------------------------------------------------------------------------------------------
def frames_spec(frames: list[int]) -> str:
    """'1-246' style ranges for l5kit_baseline.py's --frames."""
    parts, start, prev = [], frames[0], frames[0]
    for f in [*frames[1:], None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        parts.append(f"{start}-{prev}" if prev > start else f"{start}")
        if f is not None:
            start = prev = f
    return ",".join(parts)


def run_l5kit(python: str, store: Path, map_pb: Path, meta: Path, frames: list[int], repeats: int) -> dict | None:
    script = REPO / "benchmarks" / "l5kit_baseline.py"
    cmd = [python, str(script), str(store), "--frames", frames_spec(frames), "--repeats", str(repeats)]
    cmd += ["--warmup", "1", "--map", str(map_pb), "--meta", str(meta), "--no-agents"]
    print("running " + " ".join(cmd), file=sys.stderr)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"l5kit baseline failed ({proc.returncode}): {proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout)


def l5kit_cpu_ms(runs: list[dict], key: str) -> float | None:
    """CPU ms per sample of one l5kit timing: the median pass of all runs (one before lyftprep's, one after)."""
    per_pass = []
    for l5 in runs:
        r = (l5.get("results") or {}).get(key)
        if r:
            per_pass += [s / r["n_items"] * 1e3 for s in r["cpu_s_per_repeat"]]
    return statistics.median(per_pass) if per_pass else None


# ---- report --------------------------------------------------------------------------------------------------
def targets(result: dict) -> list[dict]:
    """Issue 12's loader goals, judged per core against l5kit's box-only sample (CPU time, one process)."""
    ref = (result.get("l5kit_cpu_ms_per_sample") or {}).get("box_debug")
    out = []
    for kind, row in result["rows"].items():
        if kind not in TARGETS:
            continue
        name = f"loading ≥ {TARGETS[kind]:g}× l5kit's box-only `EgoDataset` sample per core, CPU time ({kind})"
        core = row["per core"]["cpu_ms_per_sample"]
        if not ref:
            out.append({"issue": ISSUE, "target": name, "value": f"{core:.2f} ms; no l5kit reference", "met": None})
            continue
        # the spread over lyftprep's passes (l5kit's median as the reference): met only if every pass clears it
        passes = [ref / p for p in row["per core"].get("passes_ms") or [core] if p > 0]
        s = goals.spread(passes)
        value = f"{goals.spread_text(s)}; {core:.2f} vs l5kit {ref:.1f} ms per sample (medians)"
        out.append({"issue": ISSUE, "target": name, "value": value, "met": goals.judge(passes, TARGETS[kind])})
    return out


def markdown(result: dict) -> str:
    cols = [c for c in result["columns"]]
    ref = result.get("l5kit_cpu_ms_per_sample") or {}
    box, py = ref.get("box_debug"), ref.get("py_semantic")
    heads = ["input", "per core ms/sample (CPU)", "per core samples/s"]
    heads += [f"per core ÷ l5kit {n}" for n, v in (("box", box), ("py_semantic", py)) if v]
    heads += [f"{c} samples/s" for c in cols]
    heads += [f"ShardLoader {c.split()[-1]} ÷ l5kit box" for c in cols if c.startswith("ShardLoader") and box]
    heads.append("target (per core ÷ box)")
    lines = ["| " + " | ".join(heads) + " |", "|" + "|".join(["---"] + ["---:"] * (len(heads) - 1)) + "|"]
    for kind, row in result["rows"].items():
        core = row["per core"]["cpu_ms_per_sample"]
        cells = [kind, f"{core:.2f}", f"{1e3 / core:.0f}"]
        cells += [f"{v / core:.1f}×" for v in (box, py) if v]
        cells += [f"{row[c]['samples_per_s']:.0f}" for c in cols]
        cells += [f"{row[c]['samples_per_s'] * box / 1e3:.1f}×" for c in cols if c.startswith("ShardLoader") and box]
        if kind not in TARGETS:
            cells.append("–")
        else:
            met = "" if not box else (" ✅" if box / core >= TARGETS[kind] else " ❌")
            cells.append(f"≥ {TARGETS[kind]:g}×{met}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| l5kit 1.5.0, one thread, same frames (in order) | CPU ms/sample | samples/s |", "|---|---:|---:|"]
    if box:
        lines.append(f"| EgoDataset.__getitem__, box_debug | {box:.1f} | {1e3 / box:.1f} |")
    if py:
        lines.append(
            f"| EgoDataset.__getitem__, py_semantic (boxes + map: the study's input) | {py:.1f} | {1e3 / py:.1f} |"
        )
    if not (box or py):
        lines.append(f"| {result['l5kit']} | | |")
    load = [f"{x:.1f}" for x in (*result.get("loadavg_start", ())[:1], *result.get("loadavg_end", ())[:1])]
    lines += [
        "",
        f"Per core: `ShardDataset[i]` over the real scene's {result.get('samples')} samples in a fresh random order "
        "per pass, one process, every thread pool at one thread, CPU "
        "time, median pass. Workers: wall-clock samples/s of collated batches of "
        f"{result['batch_size']}. l5kit: the median pass of its runs before and after lyftprep's (frames in "
        f"order). 1-min load average at start / end: {' / '.join(load)} on {result['cpu_count']} cores.",
    ]
    for kind, parts in (result.get("breakdown") or {}).items():
        lines += ["", f"Where a {kind} sample's time goes (per core, CPU ms per sample, in place, random order):", ""]
        lines += ["| part | ms | share |", "|---|---:|---:|"]
        total = parts["total (ShardDataset[i])"]
        for name, ms in parts.items():
            lines.append(f"| {name} | {ms:.3f} | {'' if name.startswith('total') else f'{ms / total:.0%}'} |")
    return "\n".join(lines)


def profile_reader(ds, n: int = 120) -> str:
    import cProfile
    import io
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    for i in _orders(len(ds), 0)[0][:n]:
        ds[i]
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(14)
    return s.getvalue()


def l5kit_run(args, frames: list[int], result: dict) -> list[dict]:
    """One l5kit baseline run on the same frames ([] when skipped or failed; the reason goes to ``result``)."""
    if args.no_l5kit:
        result["l5kit"] = "skipped (--no-l5kit)"
        return []
    if not args.l5kit_python or not Path(args.l5kit_python).exists():
        result["l5kit"] = f"skipped: {benchmarks.l5kit_missing_message()}"
        return []
    l5 = run_l5kit(args.l5kit_python, args.zarr, args.map, args.meta, frames, args.l5kit_repeats)
    if l5 is None:
        result["l5kit"] = "failed (see stderr)"
        return []
    return [l5]


def datasets_for(cat, kinds) -> dict:
    from lyftprep.torch import ShardDataset

    return {kind: ShardDataset(cat, "real", "none", inputs=KINDS[kind][0], compact=KINDS[kind][1]) for kind in kinds}


def measure_per_core(cat, args, result: dict) -> None:
    """The per-core measure of every input form, interleaved (the issue's measure: kept between l5kit's runs)."""
    for kind, row in per_core_interleaved(datasets_for(cat, args.kinds), args.core_passes).items():
        result["rows"][kind] = {"per core": row}
        print(f"{kind:20s} per core: {row['cpu_ms_per_sample']:.3f} CPU ms/sample", file=sys.stderr)


def measure_rest(cat, args, result: dict) -> None:
    """The breakdown (compact forms) and each loader column, form by form."""
    for kind, ds in datasets_for(cat, args.kinds).items():
        row = result["rows"][kind]
        if KINDS[kind][1]:
            result["breakdown"][kind] = breakdown(ds, args.core_passes)
        for col, loader_kind, w in loader_columns(args.workers, not args.no_dataloader):
            row[col] = time_loader(ds, w, args.batch_size, args.passes, loader_kind)
            print(f"{kind:20s} {col:16s}: {row[col]['samples_per_s']:7.1f} samples/s", file=sys.stderr)
        if args.profile:
            print(f"--- ShardDataset[i] profile, {kind}\n{profile_reader(ds)}", file=sys.stderr)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zarr", type=Path, default=SAMPLE / "single_scene.zarr")
    ap.add_argument("--map", type=Path, default=SAMPLE / "maps" / "map_a.pb")
    ap.add_argument("--meta", type=Path, default=SAMPLE / "meta.json")
    ap.add_argument("--cache", type=Path, default=None, help="keep the built catalog here (default: a temp dir)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts for the loaders")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--passes", type=int, default=3, help="passes per loader column (after a warm-up pass)")
    ap.add_argument(
        "--core-passes", type=int, default=9,
        help="passes of the per-core measure and the breakdown (~0.3 s each: more of them, so that one noisy "
        "second on a shared machine moves the median less)",
    )  # fmt: skip
    ap.add_argument("--batch-size", type=int, default=4)
    default_l5 = benchmarks.find_l5kit_python()
    ap.add_argument("--l5kit-python", default=str(default_l5) if default_l5 else None)
    ap.add_argument("--l5kit-repeats", type=int, default=2)
    ap.add_argument("--no-l5kit", action="store_true")
    ap.add_argument("--no-dataloader", action="store_true", help="ShardLoader columns only")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of ShardDataset[i] per kind")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    if not (args.zarr / ".zgroup").exists():
        print(f"error: {args.zarr}: the real Lyft sample is not here", file=sys.stderr)
        return 2

    from lyftprep.catalog import Catalog
    from lyftprep.torch.workers import set_threads

    set_threads(1)
    cols = [c for c, _, _ in loader_columns(args.workers, not args.no_dataloader)]
    result: dict = {"zarr": str(args.zarr), "batch_size": args.batch_size, "rows": {}, "breakdown": {}}
    result.update({"cpu_count": os.cpu_count(), "columns": cols, "loadavg_start": os.getloadavg()})
    l5_runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench-loader-") as tmp:
        cache = args.cache or Path(tmp) / "cache"
        cat_path = build_catalog(Path(tmp), cache, args.zarr.resolve(), args.map.resolve(), args.meta.resolve())
        cat = Catalog.open(cat_path)
        frames = cat.samples("real")["frame_index"].to_list()
        result["frames"], result["samples"] = frames_spec(frames), len(frames)
        l5_runs += l5kit_run(args, frames, result)  # right before lyftprep's per-core measure and right after:
        measure_per_core(cat, args, result)  # the machine drifts
        l5_runs += l5kit_run(args, frames, result)
        measure_rest(cat, args, result)
    result["loadavg_end"] = os.getloadavg()
    if l5_runs:
        result["l5kit"] = l5_runs
        result["l5kit_cpu_ms_per_sample"] = {
            "box_debug": l5kit_cpu_ms(l5_runs, "ego_getitem_box_debug"),
            "py_semantic": l5kit_cpu_ms(l5_runs, "ego_getitem_py_semantic"),
        }
    else:
        print(f"(l5kit rows {result['l5kit']})", file=sys.stderr)
    result["targets"] = targets(result)
    result["table"] = markdown(result)
    print(result["table"])
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
