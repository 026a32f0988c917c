#!/usr/bin/env python
"""Peak memory of ``lyftprep inspect`` against the store's length: it must not grow with the number of scenes.

    .venv/bin/python -m benchmarks.bench_inspect [--scenes 2000,16265] [--frames 50] [--dir /tmp/x] [--keep]
        [--quick] [--out result.json]

For each length N, ``repeat_store`` writes the real sample scene (``../shared/data/lyft-sample``) N times (each
copy cut to ``--frames`` frames, so the 16,265-scene store of train_full's validate/test size fits a shared disk)
into ``--dir``, then ``lyftprep inspect STORE --json --no-progress`` runs in a fresh process: every scene is read
and validated, the summary is taken over at most 100 evenly spaced scenes. The peak resident memory of that
process is its ``ru_maxrss`` from ``wait4`` (the inspect process is a plain exec'd child: no fork of a big parent
inflates it). Each store is deleted after its run unless ``--keep``. Prints a Markdown table (``--out`` writes the
numbers as JSON); ``--quick`` measures 200 and 1,000 scenes. No timing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "lyft-sample" / "single_scene.zarr"


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def measure(store: Path) -> dict:
    """Wall time and peak RSS of one ``lyftprep inspect`` process over ``store``."""
    cmd = [sys.executable, "-m", "lyftprep", "inspect", str(store), "--json", "--no-progress"]
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"inspect failed ({proc.returncode}): {err}")
    return {"wall_s": time.perf_counter() - t, "peak_rss_mb": usage.ru_maxrss / 1024}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument("--scenes", default="2000,16265")
    p.add_argument("--frames", type=int, default=50, help="frames per copy (the real scene has 248)")
    p.add_argument("--dir", default="/tmp/lyftprep-bench-inspect")
    p.add_argument("--keep", action="store_true")
    p.add_argument("--quick", action="store_true", help="200 and 1,000 scenes")
    p.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    args = p.parse_args(argv)
    if args.quick:
        args.scenes = "200,1000"
    from lyftprep.synth.repeat import repeat_store

    root = Path(args.dir)
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in (int(x) for x in args.scenes.split(",")):
        store = root / f"repeat-{n}.zarr"
        t = time.perf_counter()
        repeat_store(REAL, store, n, frames=args.frames, overwrite=True)
        row = {"scenes": n, "frames": args.frames, "store_mb": _du(store) / 1e6, "write_s": time.perf_counter() - t}
        row.update(measure(store))
        rows.append(row)
        print(row, file=sys.stderr, flush=True)
        if not args.keep:
            shutil.rmtree(store)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    data = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit, "rows": rows}
    if args.out is not None:
        args.out.write_text(json.dumps(data, indent=1))
    print(markdown(data))
    return 0


def markdown(data: dict) -> str:
    """The section's table: peak RSS at each length, and the ratio of the longest to the shortest."""
    rows = data["rows"]
    lines = [
        f"{data['date']}, commit {data['commit']}: `lyftprep inspect` (validates every scene, summarises at most 100) "
        "on `repeat_store` copies of the real sample scene, a fresh process per store, peak RSS from `wait4`.",
        "",
        "| scenes | frames/scene | store MB | inspect wall s | peak RSS MB |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenes']:,} | {r['frames']} | {r['store_mb']:.0f} | {r['wall_s']:.0f} | {r['peak_rss_mb']:.0f} |"
        )
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        ratio = b["peak_rss_mb"] / a["peak_rss_mb"]
        lines += ["", f"Peak RSS at {b['scenes']:,} scenes / at {a['scenes']:,}: {ratio:.2f}× for "
                  f"{b['scenes'] / a['scenes']:.1f}× the scenes."]  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
