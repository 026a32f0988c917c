"""Run the benchmarks, keep each script's result with its provenance, and render ``BENCHMARKS.md`` from them.

    .venv/bin/python -m benchmarks.run [--quick] [--only build,map] [--json-dir DIR]   # measure, save, render
    .venv/bin/python -m benchmarks.run --render                # re-render from benchmarks/results/ only
    .venv/bin/python -m benchmarks.run --with scale=FILE.json  # take one script's result from an earlier run

Each script runs as its own subprocess, one after another (never two at once: they measure one core), with its
``--out`` JSON. Its result (that JSON, its stdout Markdown, the run's date, commit and load average: see
``benchmarks/provenance.py``) is written to ``benchmarks/results/<name>.json``, which is committed; the
document and the README's headline table (between its ``benchmarks:headline`` markers) are rendered from those
files alone, so ``--render`` reproduces them byte for byte (``tests/test_benchmarks_render.py`` checks it).
Goals are in ``benchmarks/goals.py``; a script may list its own targets as ``"targets": [{"issue", "target",
"value", "met"}]`` in its JSON; for ``bench_map.py`` they are derived here. l5kit rows need the l5kit venv
(``$L5KIT_VENV``, else ``/root/l5kit-venv``, else ``~/.cache/lyftprep/l5kit-venv``); without one they are
skipped with a message.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import benchmarks
from benchmarks import REPO, goals
from benchmarks.provenance import RESULTS, git_commit, provenance, read_results, read_unmeasured, write_result


@dataclass
class Bench:
    name: str
    script: str
    topic: str
    args: list[str] = field(default_factory=list)
    quick_args: list[str] = field(default_factory=list)


BENCHES = (
    Bench("build", "bench_build.py", "Build: per-frame cost, noise settings, bytes, scaling (issues 4, 6)", [],
          ["--quick"]),
    Bench("map", "bench_map.py", "Map crops vs l5kit's SemanticRasterizer (issue 3)", [],
          ["--rounds", "2", "--repeats", "2", "--dense-frames", "200"]),
    Bench("crop", "bench_crop.py", "Map crop: today's `MapRaster.crop` against the frozen reference it replaced",
          [], ["--passes", "3", "--dense-frames", "200"]),
    Bench("loader", "bench_loader.py", "Loader: every input form, per core and with 1–2 workers, vs l5kit (issue 12)",
          [], ["--passes", "1", "--l5kit-repeats", "1", "--no-dataloader"]),
    Bench("tracker", "bench_tracker.py", "Tracking and identity noise (speed, scores)", [], ["--repeats", "2"]),
    Bench("scale", "bench_scale.py", "Scale: 16k scenes planned, built, read and queried (issue 11)",
          ["--png", "docs/img/scale.png"], ["--quick"]),
    Bench("object_store", "bench_object_store.py", "Caches on object storage: bucket vs local disk (issue 13)", [],
          ["--quick"]),
    Bench("inspect", "bench_inspect.py", "inspect at full size: peak memory against store length (issue 21)", [],
          ["--quick"]),
    Bench("score", "bench_score.py", "`lyftprep score` vs l5kit's `compute_metrics_csv` (issue 22)", [],
          ["--agents", "20000", "--rounds", "2"]),
    Bench("bucket_epoch", "bench_bucket_epoch.py", "Epochs from a bucket ten times the local cache (issue 25)", [],
          ["--skip-delayed-uniform"]),
    Bench("perception", "bench_perception.py", "Detection noise → tracker → tracking scores (issue 26)", [], []),
    Bench("layout_ab", "bench_layout_ab.py", "Compact cache: bytes, loading and build against the layout before it "
          "(issue 24)", [], ["--rounds", "1", "--passes", "2"]),
)  # fmt: skip
LOADER_TARGETS = goals.LOADER_VS_L5KIT_V7  # older saved loader runs only; bench_loader.py lists its own
README = REPO / "README.md"
HEADLINE = (
    "<!-- benchmarks:headline (rendered by python -m benchmarks.run --render) -->",
    "<!-- /benchmarks:headline -->",
)
TIMEOUT_S = 90 * 60  # bench_scale builds 16,265 scenes


def _env(l5py: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        env[var] = "1"
    if l5py is not None:  # bench_map.py reads $L5KIT_PYTHON; the others find the venv the same way we did
        env["L5KIT_PYTHON"] = str(l5py)
        env["L5KIT_VENV"] = str(l5py.parent.parent)
    return env


def run_bench(b: Bench, quick: bool, json_dir: Path, l5py: Path | None) -> dict:
    path = REPO / "benchmarks" / b.script
    if not path.is_file():
        return {"name": b.name, "skipped": f"benchmarks/{b.script} does not exist yet"}
    args = list(b.args)
    if quick:  # only the options the script offers (another helper's script may change its flags)
        helptext = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True,
                                  env=_env(l5py), cwd=REPO).stdout  # fmt: skip
        offered = set(re.findall(r"--[\w-]+", helptext))
        i, qa = 0, b.quick_args
        while i < len(qa):
            takes_value = i + 1 < len(qa) and not qa[i + 1].startswith("--")
            if qa[i] in offered:
                args += qa[i : i + 1 + takes_value]
            i += 1 + takes_value
    out = json_dir / f"{b.name}.json"
    cmd = [sys.executable, str(path), *args, "--out", str(out)]
    print(f"== {b.script} {' '.join(args)}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env=_env(l5py), cwd=REPO, timeout=TIMEOUT_S)
        rc, stdout, stderr = res.returncode, res.stdout, res.stderr
    except subprocess.TimeoutExpired as exc:
        rc, stdout, stderr = -1, exc.stdout or "", f"timed out after {TIMEOUT_S} s"
        stdout = stdout.decode() if isinstance(stdout, bytes) else stdout
    seconds = time.perf_counter() - t0
    print(f"   {b.script}: rc {rc} in {seconds:.0f} s", file=sys.stderr, flush=True)
    data = None
    if out.is_file():
        try:
            data = json.loads(out.read_text())
        except json.JSONDecodeError:
            data = None
    notes = [  # the scripts' own "(… skipped …)" messages, kept in the document
        ln.strip()
        for ln in stderr.splitlines()
        if ln.strip().startswith("(") and re.search(r"skip|fail|not found|missing", ln, flags=re.I)
    ]
    return {
        "name": b.name,
        "script": b.script,
        "args": args,
        "rc": rc,
        "seconds": seconds,
        "markdown": stdout.strip(),
        "notes": notes,
        "stderr_tail": stderr.strip()[-1500:] if rc != 0 else "",
        "data": data,
    }


def reused(b: Bench, path: Path) -> dict:
    """A script's result from an earlier run: a saved result file (its provenance kept, marked reused) or a bare
    ``--out`` JSON (its Markdown re-rendered by the script's ``markdown``; no provenance: said so)."""
    import importlib

    doc = json.loads(path.read_text())
    if "provenance" in doc:
        return {**doc, "provenance": {**doc["provenance"], "reused_from": path.name}}
    module = importlib.import_module(f"benchmarks.{b.script.removesuffix('.py')}")
    return {"name": b.name, "script": b.script, "args": ["(from", f"{path.name})"], "rc": 0, "seconds": 0.0,
            "markdown": module.markdown(doc), "notes": [], "stderr_tail": "", "data": doc,
            "provenance": {"reused_from": path.name, "date": "unknown", "commit": "unknown", "dirty": None,
                           "run_id": f"reused:{path.name}", "loadavg_start": None, "loadavg_end": None}}  # fmt: skip


# ------------------------------------------------------------------------------------------------ targets
def _target(issue: int, target: str, value: str, met: bool | None) -> dict:
    return {"issue": issue, "target": target, "value": value, "met": met}


def _passes(timing: dict) -> list[float]:
    """A crop timing's per-pass ms (an older result without them: its median, a spread of one)."""
    return timing.get("passes_ms_per_frame") or [timing["median_ms_per_frame"]]


def _ms_text(timing: dict) -> str:
    return goals.spread_text(goals.spread(_passes(timing)), "{:.2f}", " ms")


def map_targets(data: dict | None) -> list[dict]:
    """Issue 3: ≤ 1 ms per frame whatever the density (the loader's default nearest crop), ≥ 5× on the dense map;
    each judged on the spread of its passes."""
    if not data:
        return [_target(3, "map crop ≤ 1 ms per frame, one core, whatever the density", "not measured", None),
                _target(3, "map crop ≥ 5× faster than l5kit on the dense map", "not measured", None)]  # fmt: skip
    rows = {("dense" if "dense" in r["case"] else "map_a"): r for r in data["rows"]}
    out = []
    cells, passes = [], []
    for key, label in (("map_a", "map A"), ("dense", "dense map")):
        if key in rows:
            near, lin = rows[key]["lyftprep_crop"]["nearest"], rows[key]["lyftprep_crop"]["linear"]
            cells.append(f"{label} {_ms_text(near)} (linear {goals.spread(_passes(lin))['median']:.2f})")
            passes += _passes(near)
    out.append(
        _target(3, "map crop ≤ 1 ms per frame, one core, whatever the density (consecutive frames, nearest = the "
                "loader's default)", "; ".join(cells),
                goals.judge(passes, goals.MAP_CROP_MS, at_least=False) if cells else None)
    )  # fmt: skip
    whole = rows.get("dense", {}).get("lyftprep_crop_whole_route_every_10m")
    if whole:
        near = whole["nearest"]
        out.append(
            _target(3, "same, dense map, frames 10 m apart along the whole ~20 km route (tile cache mostly cold)",
                    f"{_ms_text(near)} (p95 {near['frame_p95_ms']:.2f}; linear "
                    f"{whole['linear']['median_ms_per_frame']:.2f})",
                    goals.judge(_passes(near), goals.MAP_CROP_MS, at_least=False))
        )  # fmt: skip
    dense = rows.get("dense")
    sp = dense.get("speedup_nearest", {}).get("vs_rasterize") if dense else None
    if sp is None:
        out.append(_target(3, "map crop ≥ 5× faster than l5kit's `SemanticRasterizer.rasterize` on the dense map",
                           "not measured (no l5kit)", None))  # fmt: skip
    else:
        l5 = dense["l5kit"]["rasterize"]["median_ms_per_frame"]
        ms = dense["lyftprep_crop"]["nearest"]["median_ms_per_frame"]
        lin = dense.get("speedup_linear", {}).get("vs_rasterize")
        sp_passes = (dense.get("speedup_nearest_passes") or {}).get("vs_rasterize") or [sp]
        out.append(
            _target(3, "map crop ≥ 5× faster than l5kit's `SemanticRasterizer.rasterize` on the dense map",
                    f"{goals.spread_text(goals.spread(sp_passes))} ({l5:.2f} vs {ms:.2f} ms, medians; linear "
                    f"{lin:.1f}×)", goals.judge(sp_passes, goals.MAP_VS_L5KIT))
        )  # fmt: skip
    return out


def _find_ratios(obj, found: list[dict], ctx: dict | None = None) -> None:
    """Collect every mapping that names an ``inputs`` kind and a speed-up/ratio number (loader JSON, any shape)."""
    ctx = dict(ctx or {})
    if isinstance(obj, dict):
        for k in ("inputs", "workers", "num_workers"):
            if k in obj and isinstance(obj[k], str | int):
                ctx[k] = obj[k]
        for k, v in obj.items():
            kl = k.lower()
            if isinstance(v, int | float) and not isinstance(v, bool) and ctx.get("inputs") in LOADER_TARGETS:
                if "speedup" in kl or "ratio" in kl or "vs_l5kit" in kl:
                    found.append({**ctx, "key": k, "value": float(v)})
            elif k in LOADER_TARGETS and isinstance(v, dict | int | float) and not isinstance(v, bool):
                if isinstance(v, int | float):
                    found.append({**ctx, "inputs": k, "key": k, "value": float(v)})
                else:
                    _find_ratios(v, found, {**ctx, "inputs": k})
            else:
                _find_ratios(v, found, ctx)
    elif isinstance(obj, list):
        for v in obj:
            _find_ratios(v, found, ctx)


def loader_targets(result: dict) -> list[dict]:
    """Loader targets: bench_loader.py's own list (issue 12: per core, CPU time, against l5kit's box-only sample)
    when its JSON has one; else, for older saved runs, issue 7's against two l5kit references: its box-only sample
    (the conservative one: l5kit draws no map there, lyftprep's image holds one) and its py_semantic sample
    (boxes + map, the same content as the track-free image and the study's input)."""
    data = result.get("data")
    name = "`ShardDataset` samples/s ≥ {t:.0f}× l5kit's `EgoDataset.__getitem__`, {ref} ({kind}{extra})"
    refs_named = (("box_debug", "box-only"), ("py_semantic", "py_semantic = boxes + map"))
    if not data:
        why = result.get("skipped") or "no result"
        return [_target(12, f"loading ≥ {t:g}× l5kit's box-only `EgoDataset` sample per core, CPU time ({k})",
                        f"not measured ({why})", None) for k, t in goals.LOADER_VS_L5KIT.items()]  # fmt: skip
    if isinstance(data.get("targets"), list):
        return [{**t, "issue": t.get("issue", 7)} for t in data["targets"]]
    refs = data.get("l5kit_reference_samples_per_s") or {}
    out = []
    for ref_key, ref_label in refs_named:
        ref = refs.get(ref_key)
        if not ref:
            continue
        for kind, configs in (data.get("rows") or {}).items():
            if kind.split()[0] not in LOADER_TARGETS:
                continue
            t = LOADER_TARGETS[kind.split()[0]]
            rows = [(c, r["samples_per_s"] / ref) for c, r in (configs or {}).items()
                    if isinstance(r, dict) and isinstance(r.get("samples_per_s"), int | float)]  # fmt: skip
            cells = ", ".join(f"{c} {v:.1f}×" for c, v in rows)
            # the issue measures the loader with one and two workers; in-process figures are shown, not judged
            judged = [v for c, v in rows if re.search(r"(?<![\d.])[12] ?w(orkers?)?\b|workers?=[12]\b", c)]
            best = max(judged or [v for _, v in rows])
            extra = f"; l5kit {ref:.1f} samples/s"
            out.append(_target(7, name.format(t=t, ref=ref_label, kind=kind, extra=extra),
                               f"{cells} (best with 1–2 workers {best:.1f}×)", goals.judge(best, t)))  # fmt: skip
    if not out:
        out = [_target(7, name.format(t=t, ref="", kind=k, extra=""), "no l5kit reference in bench_loader.py's JSON",
                       None) for k, t in LOADER_TARGETS.items()]  # fmt: skip
    return out


# ------------------------------------------------------------------------------------------------ document
def _shift_headings(md: str, top: int = 3) -> str:
    """Demote a section's headings so its highest one is level ``top`` (the document owns levels 1-2)."""
    levels = [len(m.group(1)) for m in re.finditer(r"^(#+) ", md, flags=re.M)]
    if not levels:
        return md
    shift = max(0, top - min(levels))
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + shift) + " ", md, flags=re.M)


def _met_cell(met: bool | str | None) -> str:
    v = goals.verdict_of(met)
    return {None: "not measured", goals.MET: "✅ met", goals.EDGE: "⚠️ at the edge", goals.MISSED: "❌ not met"}[v]


def machine_section(machine: dict, l5_versions: dict | None, l5py: Path | None) -> list[str]:
    ram = machine.get("ram_bytes")
    pk = machine.get("packages", {})
    lines = [
        "## Machine",
        "",
        "| | |",
        "|---|---|",
        f"| date | {machine['date']} |",
        f"| CPU | {machine.get('cpu_model')} ({machine.get('cpu_count')} logical cores, "
        f"{machine.get('cores_usable')} usable) |",
        f"| RAM | {ram / 2**30:.1f} GiB |" if ram else "| RAM | unknown |",
        f"| OS | {machine.get('os')} |",
        f"| Python | {machine.get('python')} |",
        f"| load average at start | {', '.join(str(x) for x in machine.get('loadavg', []))} |",
        "| lyftprep's packages | " + ", ".join(f"{k} {v}" for k, v in pk.items()) + " |",
    ]
    if l5_versions:
        keep = ("l5kit", "numpy", "zarr", "opencv", "torch", "python", "protobuf")
        lines.append(
            f"| l5kit venv ({l5py}) | " + ", ".join(f"{k} {l5_versions[k]}" for k in keep if k in l5_versions) + " |"
        )
    else:
        lines.append(f"| l5kit venv | {benchmarks.l5kit_missing_message()} |")
    return lines


def _load(values) -> str:
    return ", ".join(f"{x:.2f}" for x in values) if values else "unknown"


def runs_section(by: dict[str, dict], unmeasured: dict[str, dict]) -> list[str]:
    """When, at which commit and under which load each section was measured; which ones an earlier run gave."""
    latest = max((r["provenance"].get("run_id", "") for r in by.values() if not r["provenance"].get("by_hand")),
                 default="")  # fmt: skip
    lines = ["## Runs", "", "| section | run date | commit | load average (start → end) | |", "|---|---|---|---|---|"]
    for b in BENCHES:
        r = by.get(b.name)
        if r is None:
            u = unmeasured.get(b.name, {})
            why = f" ({u['why']})" if u.get("why") else ""
            lines.append(f"| {b.name} | not measured since {u.get('since', 'ever')}{why} | | | |")
            continue
        p = r["provenance"]
        commit = p.get("commit", "unknown") + (" + uncommitted changes" if p.get("dirty") else "")
        how = "quick run" if p.get("quick") else "full run"
        if p.get("by_hand"):
            how = "run by hand (the script's own output, recorded; not through benchmarks.run)"
        elif p.get("reused_from"):
            how += f"; reused from {p['reused_from']}, not rerun"
        elif p.get("run_id") != latest:
            how += f"; from an earlier run ({p.get('run_id')}), not rerun in the latest ({latest})"
        load = f"{_load(p.get('loadavg_start'))} → {_load(p.get('loadavg_end'))}"
        if p.get("by_hand"):
            load = "in the section's text"
        lines.append(f"| {b.name} | {p.get('date', 'unknown')} | {commit} | {load} | {how} |")
    return lines


def collect_targets(by: dict[str, dict]) -> list[dict]:
    build = (by.get("build") or {}).get("data") or {}
    targets: list[dict] = []
    targets += map_targets((by.get("map") or {}).get("data"))
    targets += [t for t in build.get("targets", []) if t["issue"] == 4]
    targets += loader_targets(by.get("loader") or {})
    targets += [t for t in build.get("targets", []) if t["issue"] != 4]
    for name, r in by.items():  # any other script that lists its own targets in its JSON
        if name not in ("map", "build", "loader") and isinstance((r.get("data") or {}).get("targets"), list):
            targets += r["data"]["targets"]
    return targets


def document(by: dict[str, dict], unmeasured: dict[str, dict], l5py: Path | None = None) -> str:
    build = (by.get("build") or {}).get("data") or {}
    l5_versions = ((build.get("real") or {}).get("l5kit_versions")) or None
    measured = [r for r in by.values() if r["provenance"].get("machine")]  # by-hand records carry no machine
    newest = max(measured, key=lambda r: r["provenance"].get("date", ""), default=None)
    lines = [
        "# Benchmarks",
        "",
        "Rendered by `python -m benchmarks.run --render` from the results in `benchmarks/results/` (each written by "
        "the run that measured it: its date, commit and load are in the table below; see `benchmarks/README.md`). "
        "Goals are in `benchmarks/goals.py`: a goal is met only when the whole spread over passes clears it, at the "
        "edge when only part of it does. Everything is measured on one core unless a row says otherwise (OpenCV, "
        "BLAS and zarr at one thread). The machine is shared with other work and noisy (20–50 % run to run): "
        "lyftprep and l5kit run back to back in the same run, in alternating rounds where a script allows it. Treat "
        "the ratios as the result and the milliseconds as this machine's.",
        "",
        *runs_section(by, unmeasured),
        "",
    ]
    if newest is not None and newest["provenance"].get("machine"):
        lines += [*machine_section(newest["provenance"]["machine"], l5_versions, l5py), ""]
    lines += ["## Targets", "", "| issue | target | measured | |", "|---:|---|---|---|"]
    for t in collect_targets(by):
        lines.append(f"| {t['issue']} | {t['target']} | {t['value']} | {_met_cell(t['met'])} |")
    for b in BENCHES:
        r = by.get(b.name)
        lines += ["", f"## {b.topic}", ""]
        if r is None:
            u = unmeasured.get(b.name, {})
            lines.append(f"Not measured since {u.get('since', 'ever')}: no result in `benchmarks/results/`.")
            continue
        if r.get("skipped"):
            lines.append(f"Skipped: {r['skipped']}.")
            continue
        if r["provenance"].get("by_hand"):
            lines.append(f"`{r['script']} {shlex.join(r['args'])}`, run by hand; its output recorded as it was.")
        else:
            lines.append(f"`{r['script']} {' '.join(r['args'])}`, {r['seconds']:.0f} s.")
        for n in r["notes"]:
            lines += ["", n]
        if r["rc"] != 0:
            lines += ["", f"**The script failed (exit {r['rc']})**:", "", "```", r["stderr_tail"], "```"]
        if r["markdown"]:
            lines += ["", _shift_headings(r["markdown"])]
    return "\n".join(lines) + "\n"


def headline(by: dict[str, dict], unmeasured: dict[str, dict]) -> str:
    """The README's headline table: every goal, what was measured and the verdict, and when."""
    lines = ["| goal (issue) | measured | verdict |", "|---|---|---|"]
    for t in collect_targets(by):
        lines.append(f"| {t['target']} ({t['issue']}) | {t['value']} | {_met_cell(t['met'])} |")
    missing = [b.name for b in BENCHES if b.name not in by]
    if missing:
        since = sorted({unmeasured.get(n, {}).get("since", "ever") for n in missing})
        lines += ["", f"Not measured since {', '.join(since)}: {', '.join(missing)} (no result in "
                  "`benchmarks/results/`)."]  # fmt: skip
    dated = sorted({(r["provenance"].get("date", "unknown"), r["provenance"].get("commit", "unknown"))
                    for r in by.values()})  # fmt: skip
    if dated:
        lines += ["", "Measured " + "; ".join(f"{d} at {c}" for d, c in dated) + " (BENCHMARKS.md: each section's "
                  "run and load)."]  # fmt: skip
    return "\n".join(lines)


def with_headline(readme: str, table: str) -> str:
    """``readme`` with the text between the headline markers replaced by ``table``."""
    start, end = HEADLINE
    i, j = readme.find(start), readme.find(end)
    if i < 0 or j < i:
        raise ValueError(f"README.md has no {start!r} … {end!r} markers")
    return readme[: i + len(start)] + "\n" + table + "\n" + readme[j:]


def render(folder: Path = RESULTS, readme: str | None = None) -> tuple[str, str]:
    """(BENCHMARKS.md, README.md) as rendered from the result files in ``folder`` alone."""
    by = read_results(folder)
    for r in by.values():  # bench_build's verdicts and tables, re-derived from its numbers by this code
        if r.get("name") == "build" and r.get("data"):
            from benchmarks import bench_build

            r["data"] = bench_build.refresh(r["data"])
            r["markdown"] = bench_build.markdown(r["data"])
    unmeasured = read_unmeasured(folder)
    l5 = ((by.get("build") or {}).get("provenance") or {}).get("l5kit_python")
    text = document(by, unmeasured, Path(l5) if l5 else None)
    from benchmarks.study_readme import with_summary

    readme = with_headline(README.read_text() if readme is None else readme, headline(by, unmeasured))
    return text, with_summary(readme)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a shorter run of every script (fewer repeats and scales)")
    ap.add_argument("--out", type=Path, default=REPO / "BENCHMARKS.md", help="the Markdown to write")
    ap.add_argument("--results", type=Path, default=RESULTS, help="the result files (read and written)")
    ap.add_argument(
        "--json-dir", type=Path, help="keep each script's raw --out JSON here (default: a temporary folder)"
    )
    ap.add_argument("--only", help="comma-separated subset of: " + ",".join(b.name for b in BENCHES))
    ap.add_argument("--render", action="store_true", help="only rewrite --out and README.md from --results")
    ap.add_argument(
        "--with",
        dest="reuse",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="use a script's saved result (or --out JSON) instead of running it; repeatable",
    )
    args = ap.parse_args(argv)
    if not args.render:
        only = set(args.only.split(",")) if args.only else None
        l5py = benchmarks.find_l5kit_python()
        if l5py is None:
            print(f"({benchmarks.l5kit_missing_message()})", file=sys.stderr)
        run_id = benchmarks.machine_info()["date"]
        reuse = dict(item.split("=", 1) for item in args.reuse)
        with tempfile.TemporaryDirectory(prefix="lyftprep-bench-") as tmp:
            json_dir = args.json_dir or Path(tmp)
            json_dir.mkdir(parents=True, exist_ok=True)
            for b in BENCHES:
                if b.name in reuse:
                    r = reused(b, Path(reuse[b.name]))
                    write_result(r, r.pop("provenance"), args.results)
                elif only is None or b.name in only:
                    machine, commit = benchmarks.machine_info(), git_commit()  # the code that runs, not what is later
                    r = run_bench(b, args.quick, json_dir, l5py)
                    prov = provenance(run_id, machine, args.quick, [round(x, 2) for x in os.getloadavg()], commit)
                    prov["l5kit_python"] = str(l5py) if l5py else None
                    write_result(r, prov, args.results)
    text, readme = render(args.results)
    args.out.write_text(text)
    README.write_text(readme)
    print(f"wrote {args.out} and the headline of {README} from {args.results}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
