"""The build benchmark's Markdown and targets (judged against ``benchmarks/goals.py``), from its JSON alone."""

from __future__ import annotations

import os

from benchmarks import goals, ratio
from benchmarks.buildbench.scaling import FLAT_CRITERION, FLAT_MARGINAL_GROWTH, flatness
from benchmarks.goals import judge


def refresh(res: dict) -> dict:
    """Re-derive the verdicts of saved results with this code (``benchmarks.run --render``), measuring nothing."""
    sc = res.get("scaling")
    if sc and sc.get("runs"):
        workers = sorted({r["workers"] for r in sc["runs"]})
        sc["flat"], sc["criterion"] = flatness(sc["runs"], workers), FLAT_CRITERION
    res["targets"] = targets(res)
    return res


# ---------------------------------------------------------------------------------------------------- report
def _f(v, fmt: str = ".2f", unit: str = "") -> str:
    return "–" if v is None else f"{format(v, fmt)}{unit}"


def _x(v) -> str:
    return "–" if v is None else f"{v:.1f}×"


def _met(verdict: bool | str | None) -> str:
    v = goals.verdict_of(verdict)
    return "not measured" if v is None else f"**{v}**"


def _sx(s: dict | None, fmt: str = "{:.1f}", unit: str = "×", what: str = "passes") -> str:
    """A spread as a table cell: "8.5× (7.9–9.1, 4 passes)"."""
    if not s:
        return "–"
    mid = fmt.format(s["median"]) + unit
    if s["n"] == 1:
        return f"{mid} (one pass)"
    return f"{mid} ({fmt.format(s['min'])}–{fmt.format(s['max'])}, {s['n']} {what})"


def _ratio_passes(real: dict, key: str) -> list[float]:
    """The per-pass ratios of ``key`` (an older saved run without them: its one ratio, a spread of one)."""
    got = (real.get("ratio_passes") or {}).get(key)
    if got:
        return got
    v = (real.get("ratios") or {}).get(key)
    return [] if v is None else [v]


def _pct(row: dict, key: str) -> str:
    sp = row.get(f"{key}_spread")
    if sp:
        return _sx({k: 100 * v if k != "n" else v for k, v in sp.items()}, "{:.1f}", " %")
    return _f(row.get(key) and 100 * row[key], ".1f", " %")


def _all_vs_none(nz: dict) -> list[float]:
    return nz.get("all_vs_none_cpu_passes") or [nz["all_vs_none_cpu"]]


def _ratio_cell(real: dict, key: str) -> str:
    return _sx(goals.spread(_ratio_passes(real, key)))


def _cli_ratios(cli_w: dict, num: float | None, den: float | None) -> list[float]:
    """Per CLI round: ``num`` ÷ that round's marginal (``den`` None) or that round's marginal ÷ ``den``."""
    per_round = cli_w.get("marginal_cpu_ms_per_frame_rounds") or [cli_w["marginal_cpu_ms_per_frame"]]
    if den is None:
        return [v for v in (ratio(num, m) for m in per_round) if v is not None]
    return [v for v in (ratio(m, den) for m in per_round) if v is not None]


def markdown(res: dict) -> str:
    out: list[str] = []
    real = res.get("real")
    if real:
        o, l5 = real["lyftprep"], real.get("l5kit", {})
        out += [
            "### Build cost per frame, real scene (one core)",
            "",
            f"{o['n_samples']} samples (frames {o['frames'][0]}–{o['frames'][1]}), 512² at 0.25 m/px, P = 11, "
            f"H = 50; {real['rounds']} alternating rounds of l5kit then lyftprep, {real['repeats']} timed passes "
            "each after a warm-up; ms are medians of all passes; each ratio is one per pass (pass *i* of l5kit's "
            "round over pass *i* of lyftprep's), its median (min–max).",
            "",
            "| what | lyftprep ms/frame | l5kit ms/frame | l5kit ÷ lyftprep |",
            "|---|---:|---:|---:|",
        ]
        box = l5.get("ego_getitem_box_debug")
        out.append(
            "| **all three models' inputs + targets, `none`, computed and written** vs `EgoDataset.__getitem__` "
            f"(box_debug) | {o['none_ms_per_frame']:.2f} | {_f(box and box['ms_per_item'])} | "
            f"**{_ratio_cell(real, 'build_vs_ego_box')}** |"
        )
        out.append(
            f"| same, CPU time | {o['none_cpu_ms_per_frame']:.2f} | {_f(box and box['cpu_ms_per_item'])} | "
            f"{_ratio_cell(real, 'build_vs_ego_box_cpu')} |"
        )
        st = o["none_stage_ms_per_frame"]
        br = l5.get("box_rasterize")
        out.append(
            f"| static stage only (label rasters, targets, agents; written) vs `BoxRasterizer.rasterize` | "
            f"{st['static']:.2f} | {_f(br and br['ms_per_item'])} | "
            f"{_ratio_cell(real, 'static_stage_vs_box_rasterize')} |"
        )
        sem = l5.get("semantic_rasterize")
        out.append(
            f"| with the map: build + load-time map crop (nearest, {o['map_crop_ms_per_frame']:.2f}) vs box sample "
            f"+ `SemanticRasterizer.rasterize` ({_f(sem and sem['ms_per_item'])}) | "
            f"{o['none_plus_map_ms_per_frame']:.2f} | "
            f"{_f(box and sem and box['ms_per_item'] + sem['ms_per_item'])} | "
            f"{_ratio_cell(real, 'build_plus_map_vs_ego_box_plus_semantic')} |"
        )
        es = l5.get("ego_getitem_semantic_debug")
        if es:
            out.append(f"| (l5kit `EgoDataset.__getitem__`, semantic_debug, map only) | | {es['ms_per_item']:.2f} | |")
        ag = l5.get("agent_getitem_box_debug")
        if ag:
            out.append(
                f"| (l5kit `AgentDataset.__getitem__`, box_debug, one agent per item, {ag['n_items']} items) | | "
                f"{ag['ms_per_item']:.2f} | |"
            )
        out.append(
            f"| all {o['all_settings_count']} settings of `catalog.yaml` in one task | "
            f"{o['all_settings_ms_per_frame']:.2f} | | |"
        )
        out += [
            "",
            f"lyftprep's `none` build per frame by stage: scene read {st['scenes']:.3f}, "
            f"tracks {st['tracks:none']:.3f},"
            f" static {st['static']:.2f}, identity {st['identity:none']:.2f} ms.",
        ]
        if not l5:
            out += ["", f"({res.get('l5kit_note', 'l5kit rows skipped')})"]
        nz = real["noise"]
        out += [
            "",
            "### Each further noise setting, as a fraction of the first (`none`), real scene",
            "",
            f"In a task building all settings (`none` = {nz['none_ms_per_frame_in_all_task']:.2f} ms/frame there; the "
            "sample structure is computed once and shared); *alone* = a task building only that setting (scene read "
            "and structure included), as when one setting is added later. Fractions: one per pass, median (min–max).",
            "",
            "| setting | tracks ms/frame | identity ms/frame | fraction of `none` | alone ms/frame | alone fraction |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for s in nz["settings"]:
            out.append(
                f"| {s['setting']} | {s['tracks_ms_per_frame']:.3f} | {s['identity_ms_per_frame']:.3f} | "
                f"{_pct(s, 'fraction_of_none')} | {_f(s.get('alone_ms_per_frame'), '.3f')} | "
                f"{_pct(s, 'alone_fraction_of_none')} |"
            )
    cl = res.get("cli")
    if cl and real:
        o, l5 = real["lyftprep"], real.get("l5kit", {})
        box = l5.get("ego_getitem_box_debug")
        a, b = cl["scales"]
        out += [
            "",
            "### The CLI path, as users run it",
            "",
            f"`lyftprep build --noise none` in a fresh process per run (embedded Dask cluster), the real scene "
            f"repeated {a}× and {b}× (shards of the default size); marginal CPU per frame = (CPU of the {b}× run "
            f"− CPU of the {a}× run) ÷ the {246 * (b - a)} frames between them, user + system of the whole process "
            f"tree (driver and workers), so start-up cancels out; one marginal per round ({cl['rounds']} interleaved "
            "rounds): its median (min–max), the ratios against the in-process and l5kit medians.",
            "",
            "| path | CPU ms/frame | of which system | ÷ in-process | l5kit box-only ÷ this (CPU) |",
            "|---|---:|---:|---:|---:|",
            f"| in-process (`run_shard`, one shard of the default size) | {o['none_cpu_ms_per_frame']:.2f} | | 1.00× | "
            f"{_x(ratio(box and box['cpu_ms_per_item'], o['none_cpu_ms_per_frame']))} |",
        ]
        for w, c in cl["workers"].items():
            inproc = o["none_cpu_ms_per_frame"]
            marginals = c.get("marginal_cpu_ms_per_frame_rounds") or [c["marginal_cpu_ms_per_frame"]]
            out.append(
                f"| **`lyftprep build`, {w} worker(s)** | **{_sx(goals.spread(marginals), '{:.2f}', '', 'rounds')}** | "
                f"{c['marginal_sys_ms_per_frame']:.2f} | "
                f"{_sx(goals.spread(_cli_ratios(c, None, inproc)), '{:.2f}', '×', 'rounds')} | "
                f"**{_sx(goals.spread(_cli_ratios(c, box and box['cpu_ms_per_item'], None)), what='rounds')}** |"
            )
        if box:
            out.append(
                f"| l5kit `EgoDataset.__getitem__` (box_debug), one thread | {box['cpu_ms_per_item']:.2f} | | | |"
            )
        nz = real["noise"]
        out += ["", f"All {o['all_settings_count']} settings of `catalog.yaml` in one task: "
                f"**{_sx(goals.spread(_all_vs_none(nz)), '{:.2f}')}** the CPU of `none` alone (in-process, the same "
                "shard; one ratio per pass)."]  # fmt: skip
    by = res.get("bytes")
    if by:
        out += ["", "### Bytes", ""]
        names = [k for k in ("real", "sample") if k in by]
        label = {"real": "real scene", "sample": "default 8-scene synthetic sample"}
        out += [
            "| | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
            "| samples | " + " | ".join(str(by[k]["n_samples"]) for k in names) + " |",
            "| noise settings built | " + " | ".join(str(by[k]["n_settings"]) for k in names) + " |",
            f"| **one sample, `none`: all inputs + targets (static + tracks + identity + indices; target ≤ "
            f"{goals.NONE_SAMPLE_BYTES / 1e3:.0f} kB)** | "
            + " | ".join(f"**{by[k]['none_sample_bytes'] / 1e3:.1f} kB**" for k in names)
            + " |",
            "| **each further setting, per sample (max over settings; target ≤ "
            f"{goals.EXTRA_SETTING_BYTES / 1e3:.0f} kB)** | "
            + " | ".join(f"**{by[k]['extra_setting_max_bytes_per_sample'] / 1e3:.2f} kB**" for k in names)
            + " |",
            "| global map raster (once per map) | "
            + " | ".join(f"{by[k]['map_raster_bytes'] / 1e6:.2f} MB" for k in names)
            + " |",
            "| whole cache (all settings, indices, map raster) | "
            + " | ".join(f"{by[k]['cache_bytes'] / 1e6:.2f} MB" for k in names)
            + " |",
            "| raw zarr (chunk files) | " + " | ".join(f"{by[k]['raw_zarr_bytes'] / 1e6:.3f} MB" for k in names) + " |",
            "| raw zarr per sample (for comparison) | "
            + " | ".join(f"{by[k]['raw_zarr_bytes'] / by[k]['n_samples'] / 1e3:.2f} kB" for k in names)
            + " |",
            "| **cache ÷ raw** | " + " | ".join(f"**{by[k]['cache_vs_raw']:.1f}×**" for k in names) + " |",
            "",
            "Per sample per field, `none` (bytes; each array's zarr shard inside its group's zip, Parquet tables "
            "whole):",
            "",
            "| field | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        rows: dict[str, dict[str, float]] = {}
        for k in names:
            b, n = by[k], by[k]["n_samples"]
            for f, v in b["static_fields"].items():
                rows.setdefault(f"static/{f}", {})[k] = v / n
            for f, v in b["settings"]["none"]["fields"].items():
                rows.setdefault(f"{f} (none)", {})[k] = v / n
            for f, v in b["index_fields"].items():
                rows.setdefault(f"index/{f}", {})[k] = v / n
        for f, vals in rows.items():
            out.append(f"| {f} | " + " | ".join(_f(vals.get(k), ",.0f") for k in names) + " |")
        out += [
            "",
            "Each further setting, bytes per sample (tracks table + identity arrays + its agents index):",
            "",
            "| setting | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        settings = sorted({s for k in names for s in by[k]["extra_setting_bytes_per_sample"]})
        for s in settings:
            out.append(
                f"| {s} | "
                + " | ".join(_f(by[k]["extra_setting_bytes_per_sample"].get(s), ",.0f") for k in names)
                + " |"
            )
    sc = res.get("scaling")
    if sc:
        out += [
            "",
            "### Scaling with scenes and workers (synthetic, 248 frames per scene)",
            "",
            f"`run_build` of the first N scenes of one 64-scene synthetic dataset, noise settings "
            f"{', '.join(f'`{s}`' for s in sc['settings'])}, fresh process and cache per run (wall includes the "
            "embedded cluster's start, planning, the map raster and the indices). Worker-s = the stages' own "
            "seconds summed over tasks; map s = the one-off global map raster inside the wall. Peak RSS: the "
            "kernel's high-water mark (VmHWM) of each worker process and of the driver, sampled every 50 ms.",
            "",
            "| round | scenes | workers | agent rows | wall s | of which map s | wall s/scene | CPU s/scene | "
            "worker-s/scene | peak RSS per worker MB | driver peak RSS MB |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in sc["runs"]:
            if r.get("failed"):
                out.append(f"| {r.get('round', 0) + 1} | {r['scenes']} | {r['workers']} | failed | | | | | | | |")
                continue
            peaks = "/".join(f"{p / 2**20:.0f}" for p in sorted(r["worker_peak_rss_bytes"]))
            out.append(
                f"| {r.get('round', 0) + 1} | {r['scenes']} | {r['workers']} | {r['agent_rows']:,} | "
                f"{r['wall_s']:.1f} | "
                f"{r['map_raster_s']:.1f} | "
                f"{r['wall_s_per_scene']:.2f} | {r['cpu_s_per_scene']:.2f} | {r['worker_s_per_scene']:.2f} | "
                f"{peaks} | "
                f"{_f(r['driver_peak_rss_bytes'] and r['driver_peak_rss_bytes'] / 2**20, '.0f')} |"
            )
        loads = [r["loadavg_1min_before"] for r in sc["runs"] if "loadavg_1min_before" in r]
        if loads:
            out += [
                "",
                f"Machine load (1-min load average before each run, {os.cpu_count()} cores): {min(loads):.1f}–"
                f"{max(loads):.1f}. Other sessions' work shares these cores, so a second worker only helps as far "
                "as a core is free.",
            ]
        out += ["", f"Flat per-scene cost ({sc['criterion']}; judged on every round):", ""]
        for w, f in sc["flat"].items():
            for k, fr in enumerate(f.get("rounds") or [f]):
                cells = ", ".join(
                    f"{a}→{b}: {c:.2f} ({wl:.2f})"
                    for (a, b), c, wl in zip(
                        fr["doublings"], fr["cpu_marginal_s_per_scene"], fr["wall_marginal_s_per_scene"]
                    )
                )
                out.append(
                    f"- {w} worker(s), round {k + 1}, one more scene costs CPU-s (wall s): {cells}; last ÷ median of "
                    f"the earlier: {_f(fr['cpu_growth'])}× CPU ({_f(fr['wall_growth'])}× wall)"
                )
            growth = _sx(_growth_spread(f), "{:.2f}", "×", "rounds")
            out.append(f"- {w} worker(s): CPU growth {growth} → {_met(_flat_verdict(f))}")
        if sc["speedup_2_vs_1"]:
            sp = ", ".join(f"N = {n}: {v:.2f}×" for n, v in sc["speedup_2_vs_1"].items())
            out.append(f"- 2 workers vs 1 (wall): {sp}")
    return "\n".join(out)


def targets(res: dict) -> list[dict]:
    """This script's targets, each with its measured value and whether it is met (None: not measured)."""
    out = []
    real, cl = res.get("real") or {}, res.get("cli")
    passes = _ratio_passes(real, "build_vs_ego_box")
    out.append(
        {"issue": 4, "target": "build (compute + write, all three models' inputs + targets) ≥ 4× faster than "
         "l5kit's box-only `EgoDataset.__getitem__`, one core", "value": goals.spread_text(goals.spread(passes)),
         "met": judge(passes, goals.BUILD_VS_L5KIT)}
    )  # fmt: skip
    box = real.get("l5kit", {}).get("ego_getitem_box_debug")
    if real and cl:
        inproc = real["lyftprep"]["none_cpu_ms_per_frame"]
        two = cl["workers"].get("2") or next(iter(cl["workers"].values()))
        rs = _cli_ratios(two, None, inproc)
        out.append({"issue": 12, "target": "CLI marginal CPU per frame ≤ 1.15× the in-process figure",
                    "value": f"{two['marginal_cpu_ms_per_frame']:.2f} vs {inproc:.2f} ms: "
                    f"{goals.spread_text(goals.spread(rs), '{:.2f}').replace('passes', 'rounds')}",
                    "met": judge(rs, goals.CLI_VS_IN_PROCESS, at_least=False)})  # fmt: skip
        vs = _cli_ratios(two, box and box["cpu_ms_per_item"], None)
        out.append({"issue": 12, "target": "`none` via the CLI ≥ 6× l5kit's box-only sample per frame (CPU)",
                    "value": goals.spread_text(goals.spread(vs)).replace("passes", "rounds"),
                    "met": judge(vs, goals.CLI_VS_L5KIT)})  # fmt: skip
    if real.get("noise"):
        vs = _all_vs_none(real["noise"])
        out.append({"issue": 12, "target": "the default catalog's 14 settings ≤ 2× the cost of `none` alone",
                    "value": goals.spread_text(goals.spread(vs), "{:.2f}"),
                    "met": judge(vs, goals.ALL_SETTINGS_VS_NONE, at_least=False)})  # fmt: skip
    for k, label in (("real", "real scene"), ("sample", "8-scene synthetic sample")):
        b = (res.get("bytes") or {}).get(k)
        if not b:
            continue
        out.append(
            {"issue": 4, "target": f"one `none` sample ≤ {goals.NONE_SAMPLE_BYTES / 1e3:.0f} kB on disk ({label})",
             "value": f"{b['none_sample_bytes'] / 1e3:.1f} kB",
             "met": judge(b["none_sample_bytes"], goals.NONE_SAMPLE_BYTES, at_least=False)}
        )  # fmt: skip
        m = b["extra_setting_max_bytes_per_sample"]
        out.append(
            {"issue": 4, "target": f"each further noise setting ≤ {goals.EXTRA_SETTING_BYTES / 1e3:.0f} kB per sample "
             f"({label}, max of {b['n_settings'] - 1})", "value": f"{m / 1e3:.2f} kB",
             "met": judge(m, goals.EXTRA_SETTING_BYTES, at_least=False)}
        )  # fmt: skip
    for k, label in (("real", "real scene"), ("sample", "8-scene synthetic sample")):
        b = (res.get("bytes") or {}).get(k)
        if b:
            out.append(
                {"issue": 6, "target": f"cache smaller than the raw data (PEERS.md pain point 2; {label}, all "
                 f"{b['n_settings']} settings, map raster included)", "value": f"{b['cache_vs_raw']:.1f}× the raw "
                 f"zarr", "met": judge(b["cache_vs_raw"], goals.CACHE_VS_RAW, at_least=False)}
            )  # fmt: skip
    sc = res.get("scaling")
    if sc and sc["flat"]:
        vals = "; ".join(
            f"{w} worker(s): one more scene {f['cpu_marginal_s_per_scene'][-1]:.2f} CPU-s at N = "
            f"{f['doublings'][-1][0]}→{f['doublings'][-1][1]} (first round), growth over the earlier doublings' "
            f"median {_sx(_growth_spread(f), '{:.2f}', '×', 'rounds')}"
            for w, f in sc["flat"].items()
        )
        growths = [g for f in sc["flat"].values() for g in _growths(f)]
        out.append(
            {"issue": 6, "target": f"flat per-scene build cost, 1 → {max(r['scenes'] for r in sc['runs'])} scenes, "
             f"1 and 2 workers (CPU growth ≤ {FLAT_MARGINAL_GROWTH}× in every round)", "value": vals,
             "met": judge(growths, FLAT_MARGINAL_GROWTH, at_least=False)}
        )  # fmt: skip
    return out


def _growths(f: dict) -> list[float]:
    return [r["cpu_growth"] for r in f.get("rounds") or [f] if r.get("cpu_growth") is not None]


def _growth_spread(f: dict) -> dict | None:
    return goals.spread(_growths(f))


def _flat_verdict(f: dict) -> str | None:
    return judge(_growths(f), FLAT_MARGINAL_GROWTH, at_least=False)
