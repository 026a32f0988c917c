"""Part 4 of ``bench_build``: build cost and peak memory for 1 → 64 scenes with 1 and 2 embedded Dask workers,
and whether the per-scene cost stays flat."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import REPO, goals, median, ratio
from benchmarks.buildbench.common import default_catalog_parts, write_catalog

SCALING_SETTINGS = ("none", "idswitch-p0.01-1", "tracker-lyft-10hz")
SCALES = (1, 2, 4, 8, 16, 32, 64)
QUICK_SCALES = (1, 2, 4, 8)
# "Flat per-scene cost": the cost of one more scene does not grow with the number of scenes. Measured as the
# marginal CPU seconds per scene (all processes of the run, from getrusage, which the machine's other load
# disturbs less than wall time) over the last doubling of N (e.g. 32 -> 64), against the median marginal over the
# earlier doublings that start at N >= 4 (below that the start-up of the cluster and its workers dominates; the
# median, because a small-N marginal is a difference of two runs whose ~2-4 CPU-s of start-up varies by itself):
# flat when the ratio is at most FLAT_MARGINAL_GROWTH. The same ratio for wall time is reported beside it.
FLAT_MARGINAL_GROWTH = goals.FLAT_MARGINAL_GROWTH
FLAT_CRITERION = (
    f"the marginal CPU-s of one more scene over the last doubling of N is at most {FLAT_MARGINAL_GROWTH}× the median "
    "marginal over the earlier doublings from N ≥ 4"
)
STAGE_LINE = re.compile(r"stage (\w+): built (\d+) shard output\(s\) in ([\d.]+) worker-s")
MAP_LINE = re.compile(r"stage map_raster: .* \(([\d.]+) s\)")


# ---------------------------------------------------------------------------------------------------- 4: scaling
def _driver(catalog: str, workers: int, out: str) -> None:
    """One scaling run in a fresh process (``python -c``, so Dask's spawned workers re-import nothing of ours)."""
    import resource

    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    lines: list[str] = []
    cfg = load_catalog(catalog)
    t0 = time.perf_counter()
    rep = run_build(cfg, workers=workers, progress=False, log=lines.append)
    wall = time.perf_counter() - t0
    stages = {m.group(1): float(m.group(3)) for m in map(STAGE_LINE.search, lines) if m}
    maps = [float(m.group(1)) for m in map(MAP_LINE.search, lines) if m]
    result = {
        "wall_s": wall,
        "ran": dict(rep.ran),
        "failures": len(rep.failures),
        "stage_worker_s": stages,
        "map_raster_s": sum(maps),
        "maxrss_self_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "maxrss_children_bytes": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,
    }
    Path(out).write_text(json.dumps(result))


def _vm_hwm(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def run_sampled(
    cmd: list[str], interval_s: float = 0.05, log: str | None = None, usage: dict | None = None
) -> tuple[int, dict[int, dict], float]:
    """Run ``cmd``, sampling the peak RSS (VmHWM) of it and every descendant; returns (rc, pid -> peak info, CPU
    seconds of the whole process tree). ``log``: a file that receives its stdout and stderr; ``usage``: filled
    with the tree's user and system seconds."""
    import resource

    import psutil

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    sink = open(log, "w") if log else None  # closed below, after the process ends
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=sink or subprocess.DEVNULL,
        stderr=sink or subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    peaks: dict[int, dict] = {}
    root = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            procs = []
        for p in procs:
            hwm = _vm_hwm(p.pid)
            if hwm is None:
                continue
            info = peaks.get(p.pid)
            if info is None:
                try:
                    cmdline = " ".join(p.cmdline())
                except psutil.Error:
                    continue
                kind = "driver" if p.pid == proc.pid else "worker" if "spawn_main" in cmdline else "other"
                info = peaks[p.pid] = {"kind": kind, "peak_rss_bytes": 0}
            info["peak_rss_bytes"] = max(info["peak_rss_bytes"], hwm)
        time.sleep(interval_s)
    err = proc.stderr.read() if proc.stderr else ""
    if sink is not None:
        sink.close()
        err = Path(log).read_text()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(f"(scaling run failed, rc {proc.returncode}: {err.strip()[-800:]})", file=sys.stderr)
    # the driver and every descendant it waited for (its Dask workers), user + system
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if usage is not None:
        usage.update(user_s=after.ru_utime - before.ru_utime, sys_s=after.ru_stime - before.ru_stime)
    return proc.returncode, peaks, cpu_s


def scaling(tmp: Path, scales: tuple[int, ...], worker_counts: tuple[int, ...], rounds: int = 1) -> dict:
    """``rounds`` alternating rounds of every (scenes, workers) run: flatness is judged per round, on the spread."""
    from lyftprep.io import open_store
    from lyftprep.synth import generate_dataset

    features, _ = default_catalog_parts()
    n_max = max(scales)
    t0 = time.perf_counter()
    paths = generate_dataset(tmp / "synthetic", n_scenes=n_max, seed=0, n_frames=248, workers=os.cpu_count() or 1)
    gen_s = time.perf_counter() - t0
    store = open_store(paths["scenes"])
    agent_rows = {}
    for n in scales:
        f1 = int(store.scenes["frame_index_interval"][n - 1][1])
        agent_rows[n] = int(store.read_frames(f1 - 1, f1)["agent_index_interval"][0][1])
    spec = {"store": str(paths["scenes"]), "map": str(paths["map"]), "meta": str(paths["meta"])}
    runs = []
    # interleaved, so a noisy spell hits both worker counts (and every scene count of a round) alike
    for rnd, n, w in ((rnd, n, w) for rnd in range(rounds) for n in scales for w in worker_counts):
        cache = tmp / f"cache-scale-{n}-{w}"
        cat = write_catalog(
            tmp / f"scale-{n}-{w}.yaml", cache, "synthetic", {**spec, "max_scenes": n}, features,
            list(SCALING_SETTINGS),
        )  # fmt: skip
        out = tmp / f"scale-{rnd}-{n}-{w}.json"
        code = f"from benchmarks.buildbench.scaling import _driver; _driver({str(cat)!r}, {w}, {str(out)!r})"
        load = os.getloadavg()[0]
        rc, peaks, cpu_s = run_sampled([sys.executable, "-c", code])
        shutil.rmtree(cache, ignore_errors=True)
        if rc != 0 or not out.exists():
            runs.append({"round": rnd, "scenes": n, "workers": w, "failed": True})
            continue
        r = json.loads(out.read_text())
        worker_peaks = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "worker"]
        driver_peak = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "driver"]
        stage_s = sum(r["stage_worker_s"].values())
        runs.append(
            {
                "round": rnd,
                "scenes": n,
                "workers": w,
                "samples": n * 246,
                "agent_rows": agent_rows[n],
                "wall_s": r["wall_s"],
                "cpu_s": cpu_s,
                "wall_s_per_scene": r["wall_s"] / n,
                "cpu_s_per_scene": cpu_s / n,
                "worker_s_per_scene": stage_s / n,
                "map_raster_s": r["map_raster_s"],
                "stage_worker_s": r["stage_worker_s"],
                "ran": r["ran"],
                "failures": r["failures"],
                "worker_peak_rss_bytes": worker_peaks,
                "driver_peak_rss_bytes": driver_peak[0] if driver_peak else None,
                "rusage_children_maxrss_bytes": r["maxrss_children_bytes"],
                "rusage_driver_maxrss_bytes": r["maxrss_self_bytes"],
                "loadavg_1min_before": load,
            }
        )
    flat = flatness(runs, worker_counts)
    speedup = {}
    for n in scales:
        by_w = {(r["round"], r["workers"]): r["wall_s"] for r in runs if r["scenes"] == n and not r.get("failed")}
        pairs = [by_w[(k, 1)] / by_w[(k, 2)] for k in range(rounds) if (k, 1) in by_w and (k, 2) in by_w]
        if pairs:
            speedup[str(n)] = median(pairs)
    return {
        "settings": list(SCALING_SETTINGS),
        "frames_per_scene": 248,
        "generate_s": gen_s,
        "rounds": rounds,
        "runs": runs,
        "flat": flat,
        "speedup_2_vs_1": speedup,
        "criterion": FLAT_CRITERION,
    }


def flatness(runs: list[dict], worker_counts) -> dict:
    """Per worker count and round: the marginal cost of one more scene over each doubling of N; the verdict on the
    spread of the rounds' growth (``goals.judge``: met only when every round's last doubling is flat)."""
    flat = {}
    for w in worker_counts:
        per_round = []
        for rnd in sorted({r.get("round", 0) for r in runs}):
            ok = {r["scenes"]: r for r in runs
                  if r["workers"] == int(w) and r.get("round", 0) == rnd and not r.get("failed")}  # fmt: skip
            f = _round_flatness(ok)
            if f is not None:
                per_round.append(f)
        if not per_round:
            continue  # one doubling: nothing to compare it with
        growth = [f["cpu_growth"] for f in per_round if f["cpu_growth"] is not None]
        flat[str(w)] = {
            **per_round[0],
            "rounds": per_round,
            "cpu_growth": median(growth),
            "cpu_growth_spread": goals.spread(growth),
            "wall_growth": median(f["wall_growth"] for f in per_round),
            "verdict": goals.judge(growth, FLAT_MARGINAL_GROWTH, at_least=False),
        }
    return flat


def _round_flatness(ok: dict[int, dict]) -> dict | None:
    steps = list(zip(sorted(ok), sorted(ok)[1:]))
    if len(steps) < 2:
        return None

    def marginal(d, key):
        return (ok[d[1]][key] - ok[d[0]][key]) / (d[1] - d[0])

    earlier = [d for d in steps[:-1] if d[0] >= 4] or steps[:-1]
    cpu_ref = median(marginal(d, "cpu_s") for d in earlier)
    wall_ref = median(marginal(d, "wall_s") for d in earlier)
    cpu_last, wall_last = marginal(steps[-1], "cpu_s"), marginal(steps[-1], "wall_s")
    return {
        "doublings": [list(d) for d in steps],
        "cpu_marginal_s_per_scene": [marginal(d, "cpu_s") for d in steps],
        "wall_marginal_s_per_scene": [marginal(d, "wall_s") for d in steps],
        "reference": [list(d) for d in earlier],
        "cpu_growth": ratio(cpu_last, cpu_ref) if cpu_ref > 0 else None,
        "wall_growth": ratio(wall_last, wall_ref),
    }
