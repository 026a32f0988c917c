"""Detection-noise settings in the cache (issue 26): bytes per sample, build time per frame against a ``none``
build, and loading CPU against ``none``, on the real scene (study config) and a synthetic sample.

Used by ``bench_perception.py`` (its second section); runs on its own too:

    .venv/bin/python -m benchmarks.perception_cache [--rounds 2] [--passes 3] [--out result.json]

* **Bytes**: one build of every setting into a fresh cache; a setting's bytes are every file of its folders
  (its per-shard detections table, its ``detections`` group, its agents index rows and manifests) ÷ samples.
* **Build**: ``run_shard`` in-process (one core), rounds: ``none`` alone into a fresh folder (scenes, tracks,
  static, identity: what a source's first build costs), then each setting alone added to that folder (its
  tracks stage: the noise and the identity source; its identity stage: drawing the noisy stack, differences
  against the static blocks it reads back, encoding); the ratio of the setting's job's CPU to ``none``'s (the
  goal's figure: the shared machine's load moves wall time by ±50 % between rounds), and of its two stages' wall
  time to ``none``'s four.
* **Loading**: ``SampleReader[i]`` in one process, shuffled order (the same for both), CPU time
  (``process_time``), compact forms; passes alternate ``none`` and the setting; the ratio per pass.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import benchmarks  # noqa: F401  (one thread per pool before numpy is imported)
from benchmarks import goals

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DIR = REPO.parent / "shared" / "data" / "lyft-sample"
COMPOSITION = "drop-p0.1+jitter-0.3m+tracker-lyft-10hz"
SETTINGS = ("drop-p0.1", "droprun-p0.05-5f", "droprange-30m-60m", "fp-r2", "jitter-0.3m", "yawjitter-5deg",
            "sizejitter-0.2m", "confuse", "latency-2f", COMPOSITION)  # fmt: skip
LOADED = ("drop-p0.1", "jitter-0.3m", COMPOSITION)
FORMS = ("trackfree", "hybrid", "trackbased")


def _quiet(*_a, **_k) -> None:
    pass


def _catalog(path: Path, source: dict, features: dict, noise: list[str]) -> Path:
    import yaml

    doc = {"version": 1, "cache": "cache", "sources": {"s": source}, "features": features,
           "noise": {"seed": 0, "settings": noise}}  # fmt: skip
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _sizes(cache: Path, n_samples: int) -> dict[str, dict]:
    """Bytes per sample of every setting's files, by kind (detections table, group, agent rows, manifests)."""
    out = {}
    for folder in sorted((cache / "sources" / "s" / "noise").iterdir()):
        kinds: dict[str, int] = {}
        for f in folder.iterdir():
            kind = {"parquet": "table" if ".tracks." in f.name else "agent rows", "zip": "group"}.get(
                f.suffix.lstrip("."), "manifests"
            )
            kinds[kind] = kinds.get(kind, 0) + f.stat().st_size
        idx = cache / "sources" / "s" / "noise_index" / folder.name
        kinds["index"] = sum(f.stat().st_size for f in idx.iterdir()) if idx.is_dir() else 0
        out[folder.name] = {k: round(v / n_samples) for k, v in kinds.items()} | {
            "total": round(sum(kinds.values()) / n_samples)
        }
    return out


def _arrays(cache: Path) -> dict[str, dict[str, int]]:
    """Bytes per sample of each array of each detection setting's group (the zip's own layout record)."""
    import zipfile

    out = {}
    for folder in sorted((cache / "sources" / "s" / "noise").iterdir()):
        for f in folder.glob("*.identity.zarr.zip"):
            layout = json.loads(zipfile.ZipFile(f).comment)
            if layout["group"] == "detections":
                n = max(layout["n_samples"], 1)
                out[folder.name] = {k: round(v["size"] / n) for k, v in layout["arrays"].items()}
    return out


def _time_job(job, keep: bool = False) -> tuple[dict, float]:
    """(wall seconds per stage, CPU seconds of the whole job) of one ``run_shard``."""
    from lyftprep.pipeline.stages import run_shard

    c0 = time.process_time()
    res = run_shard(job)
    cpu = time.process_time() - c0
    if res.failures:
        f = res.failures[0]
        raise SystemExit(f"error: build failed at {f['stage']}: {f['message']}\n{f['traceback']}")
    if not keep:
        shutil.rmtree(job.cache, ignore_errors=True)
    return res.seconds, cpu


def build_times(cat_path: Path, tmp: Path, rounds: int, names: list[str]) -> dict:
    """Per round, `none` into a fresh folder, then each setting added to it alone. The goal is judged on CPU
    (``process_time`` of each ``run_shard``: the setting's job, its scenes read included, ÷ `none`'s whole job),
    which the shared machine's load changes far less than wall time; the stages' wall-time ratio is kept too."""
    from lyftprep.cache.storage import open_cache_fs
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.plan import plan_build

    cfg = dataclasses.replace(load_catalog(cat_path), cache=str(tmp / "plan"))  # a fresh cache: every stage stale
    (job,) = plan_build(cfg, open_cache_fs(cfg.cache), log=_quiet).jobs
    by = {s.name: s for s in job.tracks}
    frames = job.shard.n_samples
    none_job = dataclasses.replace(job, tracks=(by["none"],), identity=(by["none"],))
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    none_ms: list[float] = []
    none_cpu_ms: list[float] = []
    _time_job(dataclasses.replace(none_job, cache=str(tmp / "warm")))
    for r in range(rounds):
        # `none` into a fresh folder (a source's first build), then each setting added to that folder alone, as
        # `lyftprep build --noise X` adds it to a built cache (its identity stage reads the static label blocks)
        folder = str(tmp / f"round-{r}")
        sec, none_cpu = _time_job(dataclasses.replace(none_job, cache=folder), keep=True)
        base = sec["scenes"] + sec["tracks:none"] + sec["static"] + sec["identity:none"]
        none_ms.append(1e3 * base / frames)
        none_cpu_ms.append(1e3 * none_cpu / frames)
        for n in names:
            alone = dataclasses.replace(job, cache=folder, static=False, tracks=(by[n],), identity=(by[n],))
            s, c = _time_job(alone, keep=True)
            wall[n].append((s[f"tracks:{n}"] + s[f"identity:{n}"]) / base)
            cpu[n].append(c / none_cpu)
        shutil.rmtree(folder, ignore_errors=True)
    return {"frames": frames, "none_ms_per_frame": goals.spread(none_ms),
            "none_cpu_ms_per_frame": goals.spread(none_cpu_ms), "ratio": {n: goals.spread(v) for n, v in cpu.items()},
            "wall_ratio": {n: goals.spread(v) for n, v in wall.items()}}  # fmt: skip


def _cpu_per_sample(reader, order) -> float:
    """ms of CPU a sample over one pass in ``order``."""
    c0 = time.process_time()
    for i in order:
        reader[int(i)]
    return 1e3 * (time.process_time() - c0) / len(order)


def loading(cat_path: Path, passes: int, names: tuple[str, ...]) -> dict:
    import numpy as np

    from lyftprep.catalog import Catalog
    from lyftprep.shards.samples import SampleReader

    cat = Catalog.open(cat_path)
    out: dict[str, dict] = {}
    for form in FORMS:
        ref = SampleReader(cat, source="s", noise="none", inputs=form, compact=True)
        order = np.random.default_rng(0).permutation(len(ref))
        readers = {n: SampleReader(cat, source="s", noise=n, inputs=form, compact=True) for n in names}
        for r in (ref, *readers.values()):  # warm: files opened, tiles and tables cached
            for i in order[:20]:
                r[int(i)]

        for n, reader in readers.items():
            ratios, base_ms = [], []
            for _ in range(passes):
                a = _cpu_per_sample(ref, order)
                b = _cpu_per_sample(reader, order)
                base_ms.append(a)
                ratios.append(b / a)
            out[f"{form} compact / {n}"] = {"none_ms": goals.spread(base_ms), "ratio": goals.spread(ratios)}
    return out


def measure(tmp: Path, rounds: int, passes: int) -> dict:
    res: dict = {"settings": list(SETTINGS)}
    real = {
        "store": str(SAMPLE_DIR / "single_scene.zarr"),
        "map": str(SAMPLE_DIR / "maps" / "map_a.pb"),
        "meta": str(SAMPLE_DIR / "meta.json"),
        "split": "train",
    }
    from lyftprep.catalog import Catalog
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    for name, source, features in (
        ("real", real, {}),  # the study config: 512², P = 11, F = 50
        ("synthetic", {"synthetic": {"scenes": 2, "seed": 0, "frames": 248}, "split": "train"}, {}),
    ):
        if name == "real" and not (SAMPLE_DIR / "single_scene.zarr").is_dir():
            res[name] = None
            continue
        folder = tmp / name
        folder.mkdir()
        path = _catalog(folder / "catalog.yaml", source, features, ["none", *SETTINGS])
        t0 = time.perf_counter()
        report = run_build(load_catalog(path), workers=0, progress=False, log=_quiet)
        if report.failures:
            raise SystemExit(f"error: {report.failures[0]['message']}")
        n = Catalog.open(path).samples(source="s").height
        res[name] = {"samples": n, "build_s": round(time.perf_counter() - t0, 1),
                     "bytes": _sizes(folder / "cache", n), "arrays": _arrays(folder / "cache")}  # fmt: skip
        if name == "real":
            res[name]["build"] = build_times(path, tmp / "timing", rounds, list(SETTINGS))
            res[name]["loading"] = loading(path, passes, LOADED)
    res["targets"] = targets(res)
    return res


KEEP_BOXES = ("drop-p0.1", "droprun-p0.05-5f", "droprange-30m-60m", "fp-r2", "confuse")  # boxes missed or added
MOVE_BOXES = tuple(n for n in SETTINGS if n not in KEEP_BOXES)  # every box moves: every label block changes


def targets(res: dict) -> list[dict]:
    """The issue's three goals, one row per group of settings (the per-setting numbers are in the section)."""
    out, goal = [], goals.DETECTION_SETTING
    for name in ("real", "synthetic"):
        r = res.get(name)
        if not r:
            continue
        for label, group in (("missing / false / relabelled boxes", KEEP_BOXES), ("moved boxes", MOVE_BOXES)):
            b = [r["bytes"][s]["total"] for s in group]
            out.append({"issue": 26, "target": f"≤ 3 kB a sample per detection-noise setting, {label} ({name}, "
                        f"{len(group)} settings)", "value": f"{min(b):,}–{max(b):,} B",
                        "met": goals.judge([min(b), max(b)], goal["bytes"], at_least=False)})  # fmt: skip
    real = res.get("real") or {}
    build = (real.get("build") or {}).get("ratio", {})
    if build:
        lo, hi = min(v["min"] for v in build.values()), max(v["max"] for v in build.values())
        med = statistics.median(v["median"] for v in build.values())
        out.append({"issue": 26, "target": f"build ≤ 0.6× a `none` build per frame (real scene, CPU, {len(build)} "
                    "settings added to a built cache)", "value": f"{lo:.2f}–{hi:.2f}× (median {med:.2f}×)",
                    "met": goals.judge([lo, hi], goal["build_vs_none"], at_least=False)})  # fmt: skip
    load = real.get("loading") or {}
    if load:
        lo, hi = min(v["ratio"]["min"] for v in load.values()), max(v["ratio"]["max"] for v in load.values())
        med = statistics.median(v["ratio"]["median"] for v in load.values())
        out.append({"issue": 26, "target": "loading no slower than `none` (real scene, compact, shuffled, "
                    f"{len(load)} form × setting pairs)", "value": f"{lo:.2f}–{hi:.2f}× (median {med:.2f}×)",
                    "met": goals.judge([lo, hi], goal["loading_vs_none"], at_least=False)})  # fmt: skip
    return out


def _changed_cells(a: dict) -> str:
    """The changed blocks' bytes and their numbers' (detections group v2: label-bit rows; v1's arrays in older
    records)."""
    if "changed_bits" in a:
        return f"{a['changed_slots'] + a['changed_bits']} | {a['changed_steps']}"
    return f"{a.get('changed_blocks', '')} | {a.get('block_changes', '')}"


def _spread(sp: dict | None, fmt: str = "{:.2f}") -> str:
    return goals.spread_text(sp, fmt)


def markdown(res: dict) -> str:
    lines = [
        "### Detection-noise settings in the cache (issue 26)",
        "",
        "Bytes per sample of each setting (every file of its folders ÷ samples; `none` for comparison): its",
        "per-shard detections table (the noisy rows, positions byte-stream-split), its `detections` group (box",
        "slots, present counts, seen speed / neighbour distance, the label blocks it changes) and its agent rows.",
        "",
    ]
    for name in ("real", "synthetic"):
        r = res.get(name)
        if not r:
            lines += [f"{name}: not measured (no data)", ""]
            continue
        lines += [f"**{name}** ({r['samples']} samples):", "", "| setting | total B | table | group | agent rows | "
                  "changed blocks | numbers of changed blocks |", "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for s in ("none", *SETTINGS):
            b, a = r["bytes"][s], r["arrays"].get(s, {})
            cells = [b["total"], b.get("table", 0), b.get("group", 0), b.get("agent rows", 0)]
            blocks = _changed_cells(a)
            lines.append(f"| {s} | " + " | ".join(f"{c:,}" for c in cells) + f" | {blocks} |")
        lines.append("")
    real = res.get("real") or {}
    if real.get("build"):
        bt = real["build"]
        if "wall_ratio" in bt:  # CPU per job (the goal's figure), and the stages' wall time
            lines += [f"Build per frame (real scene, {bt['frames']} frames, one core, `run_shard` in-process): `none` "
                      f"{_spread(bt['none_cpu_ms_per_frame'], '{:.1f}').replace('×', ' ms')} of CPU "
                      f"({_spread(bt['none_ms_per_frame'], '{:.1f}').replace('×', ' ms')} wall, its stages); each "
                      "setting added to that cache alone ÷ that (min / median / max over rounds): its job's CPU "
                      "(its scenes read included), and its tracks + identity stages' wall time:", "",
                      "| setting | CPU × none | wall × none |", "|---|---:|---:|"]  # fmt: skip
            lines += [f"| {s} | {_spread(sp)} | {_spread(bt['wall_ratio'][s])} |" for s, sp in bt["ratio"].items()]
        else:  # records before the CPU figure: wall time only
            lines += [f"Build per frame (real scene, {bt['frames']} frames, one core, `run_shard` in-process): "
                      f"`none` {_spread(bt['none_ms_per_frame'], '{:.1f}').replace('×', ' ms')}; each setting's "
                      "tracks + identity stages ÷ that (min / median / max over rounds):", "",
                      "| setting | × none |", "|---|---:|"]  # fmt: skip
            lines += [f"| {s} | {_spread(sp)} |" for s, sp in bt["ratio"].items()]
        lines.append("")
    if real.get("loading"):
        lines += ["Loading CPU per sample, shuffled, compact forms (real scene), setting ÷ `none` per pass:", "",
                  "| form / setting | none ms | × none |", "|---|---:|---:|"]  # fmt: skip
        for k, v in real["loading"].items():
            lines.append(f"| {k} | {_spread(v['none_ms'], '{:.2f}').replace('×', '')} | {_spread(v['ratio'])} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--passes", type=int, default=3)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="perception-cache-") as tmp:
        res = measure(Path(tmp), args.rounds, args.passes)
    print(markdown(res))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
