#!/usr/bin/env python
"""Detection noise → tracker → tracking scores on the real scene, per family and level (issue 26).

    .venv/bin/python benchmarks/bench_perception.py [--store ../shared/data/lyft-sample/single_scene.zarr]
        [--seed 0] [--out result.json]

Each family of ``lyftprep.tracking.perception`` at a few levels (level 0 first: it equals the clean scene), with
each identity source: the dataset's ids (the detection noise alone), ``tracker-nuscenes-verbatim`` and
``tracker-lyft-10hz`` run on the noisy boxes; plus one composition of several families. Run directly through
``lyftprep.tracking.composition``. Scores against the clean scene's dataset identities (2 m gate; HOTA as
TrackEval). Then (unless ``--no-cache``) the settings built into a cache (``benchmarks/perception_cache.py``):
bytes per sample, build time per frame and loading CPU against ``none``. Prints Markdown; ``--out`` writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lyftprep.io import open_store  # noqa: E402
from lyftprep.tracking.composition import score_compositions  # noqa: E402

FAMILIES = {
    "drop": ["drop-p0", "drop-p0.1", "drop-p0.3", "drop-p0.5"],
    "droprun": ["droprun-p0.02-5f", "droprun-p0.05-5f", "droprun-p0.05-10f"],
    "droprange": ["droprange-60m-120m", "droprange-30m-80m", "droprange-20m-50m"],
    "fp": ["fp-r1", "fp-r5", "fp-r20"],
    "jitter": ["jitter-0.1m", "jitter-0.3m", "jitter-1m"],
    "yawjitter": ["yawjitter-5deg", "yawjitter-20deg"],
    "sizejitter": ["sizejitter-0.1m", "sizejitter-0.5m"],
    "confuse": ["confuse"],
    "latency": ["latency-1f", "latency-2f", "latency-5f"],
    "composed": ["drop-p0.1+jitter-0.3m+fp-r2"],
}
IDENTITY = ["", "+tracker-nuscenes-verbatim", "+tracker-lyft-10hz"]
COLUMNS = ("mota", "idf1", "hota", "deta", "assa", "num_switches", "num_misses", "num_false_positives")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default=str(REPO.parent / "shared" / "data" / "lyft-sample" / "single_scene.zarr"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--no-cache", action="store_true", help="skip the cache section (bytes, build, loading)")
    parser.add_argument("--rounds", type=int, default=3, help="cache section: build rounds")
    parser.add_argument("--passes", type=int, default=3, help="cache section: loading passes")
    args = parser.parse_args(argv)
    scene = open_store(args.store).read_scene(0)
    t0 = time.perf_counter()
    rows = []
    for family, names in FAMILIES.items():
        for name in names:
            for ident in IDENTITY:
                row = score_compositions([scene], [name + ident], seed=args.seed)[0]
                rows.append({"family": family, "level": name, "identity": ident.lstrip("+") or "dataset ids", **row})
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    meta = {"store": args.store, "seed": args.seed, "python": platform.python_version(),
            "commit": commit.stdout.strip(), "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print(f"real scene, {scene.n_frames} frames, {scene.n_agents} rows; seed {args.seed}; {meta['seconds']} s\n")
    print("| family | level | identities | " + " | ".join(COLUMNS) + " |")
    print("|---|---|---|" + "---:|" * len(COLUMNS))
    for r in rows:
        cells = [f"{r[c]:.4f}" if isinstance(r[c], float) else str(r[c]) for c in COLUMNS]
        print(f"| {r['family']} | {r['level']} | {r['identity']} | " + " | ".join(cells) + " |")
    cache = None
    if not args.no_cache:
        import tempfile

        from benchmarks import perception_cache

        with tempfile.TemporaryDirectory(prefix="perception-cache-") as tmp:
            cache = perception_cache.measure(Path(tmp), args.rounds, args.passes)
        print()
        print(perception_cache.markdown(cache))
    if args.out:
        keep = [{k: v for k, v in r.items() if not isinstance(v, list)} for r in rows]
        doc = {"meta": meta, "rows": keep, "cache": cache, "targets": (cache or {}).get("targets", [])}
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
