#!/usr/bin/env python
"""The cache layout against an earlier one, side by side in one run (issue 24): bytes, build CPU, loading CPU.

    .venv/bin/python benchmarks/bench_layout_ab.py [--baseline DIR | --baseline-rev REV] [--rounds 3] [--passes 5]
        [--out result.json]

``DIR`` (and ``--current DIR``, default this checkout) is a checkout of the code (default: ``REV``'s, by default
478c231, main before the tracks diffs, checked out into a temporary folder)
(``git archive <commit> | tar -x -C DIR``; then ``ln -s ../schemas DIR/lyftprep/schemas``, since the package
maps ``schemas/`` to ``lyftprep.schemas`` at install).
Each round runs one fresh process per code version, the versions taken in turn, each importing its own lyftprep
and doing the same work at one thread:

- **bytes**: the real scene (../shared/data/lyft-sample) and the repo's 8-scene synthetic sample, the study's
  features at ``frame_stride`` 1 and all 14 settings of ``catalog.yaml``, built in-process (no Dask); whole cache
  ÷ raw zarr chunk bytes and bytes per sample per setting (``bench_build.account``); the sample only in round 1
  (bytes do not vary).
- **build**: CPU (``time.process_time``) of that real-scene build per frame.
- **loading per core**: ``ShardDataset[i]`` compact track-free / hybrid / track-based under ``none``, an
  identity-switch setting and a tracker setting, every sample in a fresh seeded random order per pass, CPU per
  sample, ``--passes`` passes of each mode after a warm-up pass, the two modes' passes interleaved: **cached**
  (the worker's per-process trajectory blocks kept: a loader that stays in a scene a while; after the warm-up
  the one-scene sample's blocks are all cached) and **cache missing** (a trajectory cache of its own, emptied
  before every sample, so every sample reads and decodes its blocks: a shuffle over more scenes than a worker
  keeps, as on train_full; code without such a cache, the baseline, reads its per-sample arrays either way).

The loading ratio of a form is one per pass (``goals.paired_ratios``: pass *i* of the current code's round over
pass *i* of the baseline's in the same round), judged against 1 (no slower) on its spread; so is the build's.
The script prints the section's Markdown and writes the runs, the ratios and the targets to ``--out``.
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

HERE = Path(__file__).resolve().parents[1]

SAMPLE = Path(os.environ.get("LYFTPREP_SHARED", HERE.parent / "shared")) / "data" / "lyft-sample"
LOAD_SETTINGS = ("none", "idswitch-p0.01-1", "tracker-lyft-10hz")
KINDS = ("trackfree", "hybrid", "trackbased")
MODES = ("cached", "missing")  # the reader's trajectory blocks kept between samples, or emptied before each
BASELINE_REV = "478c231"  # main before the tracks diffs and the Parquet encodings (issue 24)


def _worker(code: Path, out: Path, passes: int, with_sample: bool) -> None:
    sys.path.insert(0, str(code))
    import cv2
    import torch

    import lyftprep

    if not lyftprep.__file__.startswith(str(code)):
        raise SystemExit(f"lyftprep imported from {lyftprep.__file__}, not {code}")
    # lyftprep is now bound to ``code``; this repo's benchmarks package (its byte accounting reads either layout)
    sys.path.remove(str(code))
    sys.path.insert(0, str(HERE))
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    import numpy as np

    import benchmarks
    from benchmarks.buildbench.common import default_catalog_parts, write_catalog
    from benchmarks.buildbench.sizes import account
    from lyftprep.catalog import Catalog
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build
    from lyftprep.torch.dataset import ShardDataset

    res: dict = {"code": str(code)}
    features, noise = default_catalog_parts()
    with tempfile.TemporaryDirectory(prefix="lyftprep-ab-") as tmp_s:
        tmp = Path(tmp_s)
        spec = {
            "store": str(SAMPLE / "single_scene.zarr"),
            "map": str(SAMPLE / "maps" / "map_a.pb"),
            "meta": str(SAMPLE / "meta.json"),
        }
        path = write_catalog(tmp / "real.yaml", tmp / "cache-real", "real", spec, features, noise)
        cfg = load_catalog(path)
        c0 = time.process_time()
        rep = run_build(cfg, workers=0, progress=False, log=lambda *a: None)
        build_cpu = time.process_time() - c0
        if rep.failures:
            raise SystemExit(f"real build failed: {rep.failures[0]}")
        real = account(Path(cfg.cache), "real", benchmarks.zarr_v2_chunk_bytes(SAMPLE / "single_scene.zarr"))
        res["real"] = real
        res["build_cpu_ms_per_frame"] = 1e3 * build_cpu / _n_frames(SAMPLE / "single_scene.zarr")
        cat = Catalog.open(str(path))
        load: dict = {}
        for setting in LOAD_SETTINGS:
            for kind in KINDS:
                ds = ShardDataset(cat, "real", setting, inputs=kind, compact=True)
                blocks = getattr(getattr(ds, "reader", None), "_trajectories", None)  # None: no such cache
                n = len(ds)
                rng = np.random.default_rng(0)
                for i in rng.permutation(n).tolist():  # warm-up: every block of the one-scene sample cached
                    ds[i]
                # the two modes' passes interleaved, so their ratio is measured in the same spell of the load; a
                # missing pass uses a cache of its own (emptied before every sample), the warm one stays warm
                cold = type(blocks)() if blocks is not None else None
                for _ in range(passes):
                    for mode in MODES:
                        if blocks is not None:
                            ds.reader._trajectories = cold if mode == "missing" else blocks
                        clear = cold.clear if mode == "missing" and cold is not None else None
                        order = rng.permutation(n).tolist()
                        c0 = time.process_time()
                        for i in order:
                            if clear is not None:
                                clear()
                            ds[i]
                        ms = 1e3 * (time.process_time() - c0) / n
                        load.setdefault(f"{mode}/{setting}/{kind}", []).append(ms)
        res["load_cpu_ms_per_sample"] = load
        res["trajectory_cache"] = blocks is not None
        if with_sample:
            cfg = load_catalog(HERE / "catalog.yaml", cache=str(tmp / "cache-sample"))
            rep = run_build(cfg, workers=0, progress=False, log=lambda *a: None)
            if rep.failures:
                raise SystemExit(f"sample build failed: {rep.failures[0]}")
            (source,) = cfg.sources
            inputs = next((Path(cfg.cache) / "inputs").glob("synthetic-*"))
            res["sample"] = account(Path(cfg.cache), source, benchmarks.zarr_v2_chunk_bytes(inputs / "scenes.zarr"))
    out.write_text(json.dumps(res, default=str))


def _summary(runs: list[dict]) -> dict:
    first = runs[0]
    out = {"code": first["code"]}
    for kind in ("real", "sample"):
        if kind in first:
            a = first[kind]
            out[kind] = {
                "n_samples": a["n_samples"],
                "cache_bytes": a["cache_bytes"],
                "raw_zarr_bytes": a["raw_zarr_bytes"],
                "cache_vs_raw": a["cache_vs_raw"],
                "none_sample_bytes": a["none_sample_bytes"],
                "extra_setting_bytes_per_sample": a["extra_setting_bytes_per_sample"],
                "static_fields_per_sample": {k: v / a["n_samples"] for k, v in a["static_fields"].items()},
                "index_fields_per_sample": {k: v / a["n_samples"] for k, v in a["index_fields"].items()},
                "setting_fields_per_sample": {
                    name: {k: v / a["n_samples"] for k, v in st["fields"].items()} for name, st in a["settings"].items()
                },
            }
    out["build_cpu_ms_per_frame"] = [r["build_cpu_ms_per_frame"] for r in runs]
    out["trajectory_cache"] = first.get("trajectory_cache", False)
    out["load_cpu_ms_per_sample"] = {
        k: [r["load_cpu_ms_per_sample"][k] for r in runs] for k in runs[0]["load_cpu_ms_per_sample"]
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, help="a checkout of the earlier code (default: --baseline-rev's)")
    ap.add_argument("--baseline-rev", default=BASELINE_REV, help="the commit to check out when --baseline is absent")
    ap.add_argument("--current", type=Path, default=HERE, help="the code to compare (default: this checkout)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--with-sample", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        _worker(args.worker, args.worker_out, args.passes, args.with_sample)
        return 0
    with tempfile.TemporaryDirectory(prefix="lyftprep-ab-base-") as base:
        args.baseline_given = args.baseline is not None
        if args.baseline is None:
            args.baseline = _checkout(args.baseline_rev, Path(base))
        return _compare(args)


def _checkout(rev: str, folder: Path) -> Path:
    """``rev``'s tree in ``folder`` (``git archive``), importable as it would be installed."""
    tar = subprocess.run(["git", "-C", str(HERE), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=tar, check=True)
    (folder / "lyftprep" / "schemas").symlink_to("../schemas")
    return folder


def _compare(args: argparse.Namespace) -> int:
    codes = {"baseline": args.baseline.resolve(), "current": args.current.resolve()}
    runs: dict[str, list[dict]] = {k: [] for k in codes}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, code in codes.items():
                out = Path(tmp) / f"{name}-{r}.json"
                cmd = [sys.executable, __file__, "--baseline", str(args.baseline), "--passes", str(args.passes),
                       "--worker", str(code), "--worker-out", str(out)]  # fmt: skip
                if r == 0:
                    cmd.append("--with-sample")
                subprocess.run(cmd, check=True, cwd=tmp, env=env)
                runs[name].append(json.loads(out.read_text()))
                print(f"(round {r} {name} done)", file=sys.stderr)
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "baseline_rev": None if args.baseline_given else args.baseline_rev,
        "rounds": args.rounds,
        "passes": args.passes,
        "runs": {k: _summary(v) for k, v in runs.items()},
    }
    res["ab"] = _ratios(runs)
    res["targets"] = _targets(res)
    print(_markdown(res))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


def _goals():
    """``benchmarks.goals``, imported in the parent only (a worker binds lyftprep to its checkout before anything
    of this repo is imported)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    from benchmarks import goals

    return goals


def _n_frames(store: Path) -> int:
    return int(json.loads((store / "frames" / ".zarray").read_text())["shape"][0])


def _ratios(runs: dict[str, list[dict]]) -> dict:
    """Per loading configuration and for the build: the current code's spread, the baseline's, and one ratio per
    pass (current ÷ baseline, pass *i* of the same round: ``goals.paired_ratios``)."""
    out: dict = {"load": {}}
    for key in runs["current"][0]["load_cpu_ms_per_sample"]:
        cur = [r["load_cpu_ms_per_sample"][key] for r in runs["current"]]
        # the baseline has no trajectory cache: its "missing" passes are its cached ones' twins (measured again)
        base = [r["load_cpu_ms_per_sample"][key] for r in runs["baseline"]]
        out["load"][key] = {
            "current": _goals().spread(v for p in cur for v in p),
            "baseline": _goals().spread(v for p in base for v in p),
            "ratio": _goals().spread(_goals().paired_ratios(cur, base)),
        }
    # what a cache miss costs the same code: missing ÷ cached, pass by pass (interleaved in one process)
    out["miss_vs_cached"] = {}
    for side, rs in runs.items():
        for kind in KINDS:
            ratios = []
            for r in rs:
                load = r["load_cpu_ms_per_sample"]
                for setting in LOAD_SETTINGS:
                    ratios += _goals().paired_ratios(
                        [load[f"missing/{setting}/{kind}"]], [load[f"cached/{setting}/{kind}"]]
                    )
            out["miss_vs_cached"][f"{side}/{kind}"] = _goals().spread(ratios)
    cur = [[r["build_cpu_ms_per_frame"]] for r in runs["current"]]
    base = [[r["build_cpu_ms_per_frame"]] for r in runs["baseline"]]
    out["build"] = {"current": _goals().spread(v for p in cur for v in p),
                    "baseline": _goals().spread(v for p in base for v in p),
                    "ratio": _goals().spread(_goals().paired_ratios(cur, base))}  # fmt: skip
    return out


def _form(ab: dict, mode: str, kind: str) -> dict:
    """One form's ratios over the loading settings, pooled: min of the mins, median of the medians, max."""
    rs = [v["ratio"] for k, v in ab["load"].items() if k.startswith(f"{mode}/") and k.endswith(f"/{kind}")]
    rs = [r for r in rs if r]
    if not rs:
        return {}
    return {"min": min(r["min"] for r in rs), "median": statistics.median(r["median"] for r in rs),
            "max": max(r["max"] for r in rs), "n": sum(r["n"] for r in rs)}  # fmt: skip


def _targets(res: dict) -> list[dict]:
    cur, base, ab = res["runs"]["current"], res["runs"]["baseline"], res["ab"]
    out = []
    for name, what in (("real", "real scene"), ("sample", "8-scene synthetic sample")):
        if name in cur:
            v, was = cur[name]["cache_vs_raw"], base.get(name, {}).get("cache_vs_raw")
            target = f"whole cache ≤ 4× the raw zarr, all 14 settings, frame_stride 1 ({what})"
            out.append({"issue": 24, "target": target,
                        "value": f"{v:.2f}×" + (f" (was {was:.2f}×)" if was else ""),
                        "met": _goals().judge(v, 4.0, at_least=False)})  # fmt: skip
    if "real" in cur:
        ext = cur["real"]["extra_setting_bytes_per_sample"]
        switch = max(b for k, b in ext.items() if k.startswith("idswitch"))
        trackers = max(b for k, b in ext.items() if k.startswith("tracker"))
        out.append({"issue": 24, "target": "each further identity-switch setting ≤ 0.3 kB a sample (real scene, max)",
                    "value": f"{switch:.0f} B", "met": _goals().judge(switch, 300, at_least=False)})  # fmt: skip
        out.append({"issue": 24, "target": "each tracker setting ≤ 1 kB a sample (real scene, max)",
                    "value": f"{trackers:.0f} B", "met": _goals().judge(trackers, 1000, at_least=False)})  # fmt: skip
    for mode, what in (("cached", "trajectory blocks in the worker's cache"),
                       ("missing", "trajectory blocks not cached (every sample decodes its blocks)")):  # fmt: skip
        forms = {k: _form(ab, mode, k) for k in KINDS}
        forms = {k: f for k, f in forms.items() if f}
        if not forms:
            continue
        lo, hi = min(f["min"] for f in forms.values()), max(f["max"] for f in forms.values())
        value = ", ".join(f"{k} {f['min']:.2f} / {f['median']:.2f} / {f['max']:.2f}" for k, f in forms.items())
        out.append({"issue": 24, "target": f"loading per core no slower than the layout before (compact, shuffled; "
                    f"{what}): current ÷ before per pass, min / median / max", "value": value,
                    "met": _goals().judge([lo, hi], 1.0, at_least=False)})  # fmt: skip
    b = ab["build"]["ratio"]
    if b:
        out.append({"issue": 24, "target": "build per frame no slower than the layout before (real scene, 14 settings)",
                    "value": f"{b['min']:.2f} / {b['median']:.2f} / {b['max']:.2f} per round",
                    "met": _goals().judge([b["min"], b["max"]], 1.0, at_least=False)})  # fmt: skip
    return out


def _sp(s: dict | None, fmt: str = "{:.2f}") -> str:
    if not s:
        return "–"
    return " / ".join(fmt.format(s[k]) for k in ("min", "median", "max"))


def _markdown(res: dict) -> str:
    cur, base, ab = res["runs"]["current"], res["runs"]["baseline"], res["ab"]
    rev = res.get("baseline_rev") or "the given baseline checkout"
    lines = [
        f'{res["date"]}: this checkout against {rev} ("before"), {res["rounds"]} alternating rounds of one fresh '
        f"process per code version, {res['passes']} timed passes per loading configuration after a warm-up. The "
        "study's features (512², 0.25 m/px, P = 11, F = 50), `frame_stride` 1, all 14 settings of `catalog.yaml`, "
        "built in-process at one thread. Samples are equal bit for bit to the frozen references "
        "(tests/shards/test_layout_equality.py).",
        "",
    ]
    if "real" in cur:
        lines += ["| | real scene: before | after | 8-scene synthetic sample: before | after |",
                  "|---|---:|---:|---:|---:|"]  # fmt: skip

        def row(label: str, get, fmt: str) -> str:
            cells = []
            for name in ("real", "sample"):
                for side in (base, cur):
                    v = get(side[name]) if name in side else None
                    cells.append(fmt.format(v) if v is not None else "–")
            return f"| {label} | " + " | ".join(cells) + " |"

        lines += [
            row("samples", lambda a: a["n_samples"], "{:,}"),
            row("**whole cache ÷ raw zarr (14 settings, map raster, indices)**", lambda a: a["cache_vs_raw"],
                "**{:.2f}×**"),
            row("whole cache", lambda a: a["cache_bytes"] / 1e6, "{:.2f} MB"),
            row("raw zarr (chunk files)", lambda a: a["raw_zarr_bytes"] / 1e6, "{:.3f} MB"),
            row("one `none` sample (static + none + indices)", lambda a: a["none_sample_bytes"] / 1e3, "{:.2f} kB"),
            row("each further identity-switch setting, per sample (max)",
                lambda a: max(v for k, v in a["extra_setting_bytes_per_sample"].items() if k.startswith("idswitch")),
                "{:.0f} B"),
            row("each tracker setting, per sample (max)",
                lambda a: max(v for k, v in a["extra_setting_bytes_per_sample"].items() if k.startswith("tracker")),
                "{:.0f} B"),
        ]  # fmt: skip
        lines += ["", "The static group's arrays now (real scene, bytes a sample):", "", "| field | bytes a sample |",
                  "|---|---:|"]  # fmt: skip
        lines += [f"| {k} | {v:,.0f} |" for k, v in cur["real"]["static_fields_per_sample"].items()]
        lines.append("")
    lines += [
        "Loading per core, CPU ms a sample (min / median / max over every pass of every round) and the ratio after ÷ "
        "before (one per pass, pass *i* of the same round). **cached**: the worker's trajectory blocks kept (after "
        "the warm-up, every block of the one-scene sample is cached); **missing**: the reader's trajectory cache "
        "emptied before every sample, so each sample reads and decodes its blocks (a shuffle over more scenes than "
        "a worker keeps). "
        + ("The baseline has no trajectory cache: its two rows are the same work measured twice."
           if not base.get("trajectory_cache") else ""),
        "",
        "| blocks | setting | form | before ms | after ms | after ÷ before |",
        "|---|---|---|---:|---:|---:|",
    ]  # fmt: skip
    for key, v in ab["load"].items():
        mode, setting, kind = key.split("/")
        lines.append(f"| {mode} | {setting} | {kind} | {_sp(v['baseline'])} | {_sp(v['current'])} | "
                     f"{_sp(v['ratio'])} |")  # fmt: skip
    lines += ["", "Per form, pooled over the three settings (min of the minima / median of the medians / max):", "",
              "| form | cached: after ÷ before | missing: after ÷ before |", "|---|---:|---:|"]  # fmt: skip
    for kind in KINDS:
        lines.append(f"| {kind} | {_sp(_form(ab, 'cached', kind))} | {_sp(_form(ab, 'missing', kind))} |")
    lines += ["", "What a cache miss costs each code itself: missing ÷ cached, one per pass (the two modes' passes "
              "interleaved in one process, so each pair is measured in the same spell of the load; the baseline "
              "does the same work in both):", "", "| form | before | after |", "|---|---:|---:|"]  # fmt: skip
    for kind in KINDS:
        mc = ab["miss_vs_cached"]
        lines.append(f"| {kind} | {_sp(mc.get(f'baseline/{kind}'))} | {_sp(mc.get(f'current/{kind}'))} |")
    b = ab["build"]
    lines += ["", "Build CPU per frame (real scene, 14 settings, one per round): before "
              f"{_sp(b['baseline'], '{:.1f}')} ms, after {_sp(b['current'], '{:.1f}')} ms, "
              f"after ÷ before {_sp(b['ratio'])}."]  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
