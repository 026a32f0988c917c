#!/usr/bin/env python
"""The cache layout against an earlier one, side by side in one run (issue 24): bytes, build CPU, loading CPU.

    .venv/bin/python benchmarks/bench_layout_ab.py [--baseline DIR | --baseline-rev REV] [--rounds 2] [--passes 5]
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
  sample, median of ``--passes`` passes after a warm-up pass.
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
        res["build_cpu_ms_per_frame"] = 1e3 * build_cpu / 248
        cat = Catalog.open(str(path))
        load: dict = {}
        for setting in LOAD_SETTINGS:
            for kind in KINDS:
                ds = ShardDataset(cat, "real", setting, inputs=kind, compact=True)
                n = len(ds)
                rng = np.random.default_rng(0)
                per = []
                for p in range(passes + 1):
                    order = rng.permutation(n)
                    c0 = time.process_time()
                    for i in order:
                        ds[int(i)]
                    if p:
                        per.append(1e3 * (time.process_time() - c0) / n)
                load[f"{setting}/{kind}"] = statistics.median(per)
        res["load_cpu_ms_per_sample"] = load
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
    out["load_cpu_ms_per_sample"] = {
        k: [r["load_cpu_ms_per_sample"][k] for r in runs] for k in runs[0]["load_cpu_ms_per_sample"]
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, help="a checkout of the earlier code (default: --baseline-rev's)")
    ap.add_argument("--baseline-rev", default=BASELINE_REV, help="the commit to check out when --baseline is absent")
    ap.add_argument("--current", type=Path, default=HERE, help="the code to compare (default: this checkout)")
    ap.add_argument("--rounds", type=int, default=2)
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
        "runs": {k: _summary(v) for k, v in runs.items()},
    }
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
