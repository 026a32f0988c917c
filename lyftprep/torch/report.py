"""The study's tables and figures from evaluation results (``lyftprep evaluate`` CSVs).

Tables (Markdown): the noise-free comparison (the paper's Table 1), the subsets (its Fig. 4: ADE on fast, dense
and non-dense agents with the change against all fast agents), the identity-switch sweep (its Fig. 5), the three
switch modes at 1 % (its Fig. 6) and the real tracker (its Table 2 and Fig. 7). Figures (PNG, matplotlib's Agg
backend): ADE against the switch probability, the subsets' ADE, the modes' ADE. Sections whose settings were not
evaluated are left out. The report opens with the evaluation protocol (pipelines/PROTOCOL.md); every table row
and every figure says how many agents it counts: scored, dropped for a shared output cell, dropped for a short
future. One report holds one protocol (mixing them would compare different agents and horizons).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import polars as pl

from lyftprep.torch.evaluate import markdown_table

MODEL_ORDER = ("track-free CNN", "track-based CNN", "hybrid CNN-LSTM")
# result column → table heading: the agents a row counts
COUNTS = {
    "agents": "scored",
    "dropped_shared_cell": "dropped: shared cell",
    "dropped_short_future": "dropped: short future",
}
LEGACY_PROTOCOL = "available"  # results written before protocols existed scored every available step


def _parse(noise: str):
    from lyftprep.tracking.settings import NoiseSetting

    try:
        return NoiseSetting.parse(noise)
    except Exception:
        return None


def load_results(paths: Sequence[str]) -> pl.DataFrame:
    """Concatenate evaluation CSVs (later files win on repeated (model, source, noise, subset) rows)."""
    from lyftprep.errors import BadInputError

    frames = []
    need = {"model", "noise", "subset", "agents", "AT", "CT", "ADE", "FDE"}
    for p in paths:
        try:
            df = pl.read_csv(p)
        except (OSError, pl.exceptions.PolarsError) as exc:
            raise BadInputError(f"results '{p}'", f"unreadable: {str(exc).splitlines()[0]}") from None
        missing = sorted(need - set(df.columns))
        if missing:
            raise BadInputError(f"results '{p}'", f"missing column(s) {', '.join(missing)} (not an evaluate CSV?)")
        frames.append(_with_protocol(df.with_columns(pl.col("agents").cast(pl.Int64))))
    if not frames:
        raise BadInputError("report", "no results files given")
    df = pl.concat(frames, how="diagonal_relaxed")
    keys = [c for c in ("model", "train_noise", "source", "protocol", "noise", "subset") if c in df.columns]
    return df.unique(subset=keys, keep="last", maintain_order=True)


def _with_protocol(df: pl.DataFrame) -> pl.DataFrame:
    """Results from before protocols existed: the ``available`` protocol, the dropped counts unknown (null)."""
    if "protocol" not in df.columns:
        df = df.with_columns(pl.lit(LEGACY_PROTOCOL).alias("protocol"))
    missing = [c for c in COUNTS if c not in df.columns]
    return df.with_columns(pl.lit(None, dtype=pl.Int64).alias(c) for c in missing)


def protocol_of(df: pl.DataFrame) -> tuple[str, int | None, float | None]:
    """(protocol, H steps, H seconds) of a results frame; refuses a frame that mixes protocols or horizons."""
    from lyftprep.errors import BadInputError

    df = _with_protocol(df)
    keys = [c for c in ("protocol", "horizon_steps", "horizon_s") if c in df.columns]
    found = df.select(keys).unique().rows()
    if len(found) != 1:
        raise BadInputError("report", f"results of several protocols or horizons {sorted(found)}: report each apart")
    protocol, *horizon = found[0]
    return protocol, *(horizon or [None, None])


def protocol_text(df: pl.DataFrame) -> str:
    """The report's opening paragraph: protocol, horizon, the scored source."""
    from lyftprep.torch.protocol import describe

    protocol, steps, seconds = protocol_of(df)
    if steps:
        text = describe(protocol, steps, seconds / steps)
    else:
        text = f"Protocol `{protocol}` (horizon not recorded: results written before protocols existed)."
    if "source" in df.columns:
        splits = df.select([c for c in ("source", "split") if c in df.columns]).unique().rows()
        text += " Scored on: " + ", ".join(" / ".join(str(v) for v in r) for r in sorted(splits)) + "."
    return text + " Counts: agents scored, dropped for a shared cell, dropped for a short future."


def _counts(df: pl.DataFrame, subset: str, models=None, noises=None) -> dict[str, str]:
    """The count columns of the matching rows: one number where they agree, else their range (lo–hi)."""
    sel = df.filter(pl.col("subset") == subset)
    if models is not None:
        sel = sel.filter(pl.col("model").is_in(list(models)))
    if noises is not None:
        sel = sel.filter(pl.col("noise").is_in(list(noises)))
    out = {}
    for col, head in COUNTS.items():
        vals = sorted(set(sel[col].drop_nulls().to_list())) if col in sel.columns else []
        out[head] = "–" if not vals else str(vals[0]) if len(vals) == 1 else f"{vals[0]}–{vals[-1]}"
    return out


def _models(df: pl.DataFrame) -> list[str]:
    present = df["model"].unique().to_list()
    return [m for m in MODEL_ORDER if m in present] + sorted(m for m in present if m not in MODEL_ORDER)


def _value(df: pl.DataFrame, model: str, noise: str, subset: str, metric: str) -> float | None:
    sel = df.filter((pl.col("model") == model) & (pl.col("noise") == noise) & (pl.col("subset") == subset))
    return None if sel.height == 0 else float(sel[metric][0])


def _pct(x: float | None, ref: float | None) -> str:
    if x is None or ref is None or ref != ref or x != x or ref == 0:
        return "–"
    return f"{100.0 * (x - ref) / ref:+.1f} %"


def noise_free_table(df: pl.DataFrame) -> pl.DataFrame | None:
    sel = df.filter((pl.col("noise") == "none") & (pl.col("subset") == "all"))
    if sel.height == 0:
        return None
    rows = []
    for m in _models(sel):
        r = sel.filter(pl.col("model") == m).row(0, named=True)
        metrics = {k: r[k] for k in ("AT", "CT", "ADE", "FDE")}
        rows.append({"model": m, **metrics, **_counts(sel, "all", [m])})
    return pl.DataFrame(rows)


def subsets_table(df: pl.DataFrame, noise: str = "none") -> pl.DataFrame | None:
    """Per model and subset: ADE, its change against all fast agents, and the agents it counts."""
    rows = []
    subsets = df["subset"].unique(maintain_order=True).to_list()
    for m in _models(df):
        fast = _value(df, m, noise, "fast", "ADE")
        if fast is None:
            continue
        for sub in subsets:
            ade = _value(df, m, noise, sub, "ADE")
            change = "–" if sub == "fast" else _pct(ade, fast)
            rows.append({"model": m, "subset": sub, "ADE": ade, "vs fast": change, **_counts(df, sub, [m], [noise])})
    return pl.DataFrame(rows) if rows else None


def sweep_points(df: pl.DataFrame, mode: str = "1") -> list[tuple[float, str]]:
    """(p, setting name) of the evaluated identity-switch settings of ``mode``, by p (``none`` counts as p = 0
    only when no ``idswitch-p0-<mode>`` was evaluated)."""
    pts = {}
    for name in df["noise"].unique().to_list():
        s = _parse(name)
        if s is not None and s.kind == "idswitch" and s.mode == mode:
            pts[float(s.p)] = name
    if 0.0 not in pts and "none" in df["noise"].to_list():
        pts[0.0] = "none"
    return sorted(pts.items())


def sweep_table(df: pl.DataFrame, subset: str = "all") -> pl.DataFrame | None:
    pts = sweep_points(df)
    if len(pts) < 2:
        return None
    rows = []
    for p, name in pts:
        row = {"switch chance per track": f"{100 * p:g} %", "setting": name}
        for m in _models(df):
            row[f"ADE {m}"] = _value(df, m, name, subset, "ADE")
        rows.append({**row, **_counts(df, subset, noises=[name])})
    return pl.DataFrame(rows)


def modes_table(df: pl.DataFrame, p: float = 0.01, subset: str = "all") -> pl.DataFrame | None:
    from lyftprep.tracking.settings import idswitch_name

    names = {mode: idswitch_name(p, mode) for mode in ("1", "2", "N")}
    if not any(n in df["noise"].to_list() for n in names.values()):
        return None
    rows = []
    for m in _models(df):
        base = _value(df, m, "none", subset, "ADE")
        row: dict = {"model": m, "ADE none": base}
        for mode, name in names.items():
            v = _value(df, m, name, subset, "ADE")
            row[f"ADE mode {mode}"] = v
            row[f"mode {mode} vs none"] = _pct(v, base)
        rows.append({**row, **_counts(df, subset, [m], ["none", *names.values()])})
    return pl.DataFrame(rows)


def tracker_table(df: pl.DataFrame) -> pl.DataFrame | None:
    trackers = sorted(n for n in df["noise"].unique().to_list() if n.startswith("tracker-"))
    if not trackers:
        return None
    rows = []
    for name in ["none", *trackers]:
        for m in _models(df):
            sel = df.filter((pl.col("model") == m) & (pl.col("noise") == name) & (pl.col("subset") == "all"))
            if sel.height == 0:
                continue
            r = sel.row(0, named=True)
            rows.append(
                {
                    "noise": name,
                    "model": m,
                    "AT": r["AT"],
                    "CT": r["CT"],
                    "ADE": r["ADE"],
                    "FDE": r["FDE"],
                    "ADE dense": _value(df, m, name, "dense", "ADE"),
                    **_counts(df, "all", [m], [name]),
                }
            )
    return pl.DataFrame(rows)


# ---- perception noise: prediction error against the level of each detection-noise family ------------------------
# (family, parameter) → the axis label of a sweep's level; other families say their parameter's name
LEVEL_LABELS = {("drop", "p"): "missed-detection chance p", ("jitter", "sigma_m"): "position jitter σ (m)"}
DETECTION_COUNTS = {
    "gt_detection_missing": "gt detection missing",
    "gt_detection_duplicated": "gt detection duplicated",
}


@dataclass(frozen=True)
class DetectionSweep:
    """One family's evaluated levels: settings of a single one-parameter noise part under one identity stage
    (``none`` or a tracker); its 0 point is that stage on the dataset's boxes when no level-0 setting was
    evaluated (``none``, or the tracker alone)."""

    family: str
    param: str
    identity: str
    points: tuple[tuple[float, str], ...]  # (level, setting), by level

    @property
    def label(self) -> str:
        return self.family if self.identity == "none" else f"{self.family} + {self.identity}"

    @property
    def level_label(self) -> str:
        return LEVEL_LABELS.get((self.family, self.param), f"{self.family} {self.param}")


def detection_sweeps(df: pl.DataFrame) -> list[DetectionSweep]:
    """The detection-noise sweeps of a results frame (those with two levels or more), plain families first."""
    from lyftprep.tracking.composition import Composition
    from lyftprep.tracking.perception import is_detection_noise

    names = df["noise"].unique(maintain_order=True).to_list()
    found: dict[tuple[str, str, str], dict[float, str]] = {}
    for name in names:
        if not is_detection_noise(name):
            continue
        try:
            comp = Composition.parse(name)
        except Exception:  # a hook of the catalog's (not known here): no sweep of its own
            continue
        if len(comp.parts) != 1 or len(comp.parts[0].params) != 1:
            continue
        ((param, value),) = comp.parts[0].params.items()
        found.setdefault((comp.parts[0].family, param, comp.identity.name), {})[float(value)] = name
    sweeps = []
    for (family, param, identity), pts in found.items():
        if 0.0 not in pts and identity in names:
            pts[0.0] = identity
        if len(pts) >= 2:
            sweeps.append(DetectionSweep(family, param, identity, tuple(sorted(pts.items()))))
    return sorted(sweeps, key=lambda s: (s.identity != "none", s.identity, s.family))


def _detection_counts(df: pl.DataFrame, model: str, noise: str, subset: str) -> dict[str, str]:
    sel = df.filter((pl.col("model") == model) & (pl.col("noise") == noise) & (pl.col("subset") == subset))
    out = {}
    for col, head in DETECTION_COUNTS.items():
        vals = sel[col].drop_nulls().to_list() if col in sel.columns else []
        out[head] = str(int(vals[0])) if vals else "–"
    return out


def perception_table(df: pl.DataFrame, subset: str = "all") -> pl.DataFrame | None:
    """One row per (sweep, level, model): AT, CT, ADE, FDE (metres), ADE on dense agents, the agents scored and,
    of those, the ones whose own present detection is missing or duplicated (pipelines/PROTOCOL.md)."""
    rows = []
    for sweep in detection_sweeps(df):
        for level, name in sweep.points:
            for m in _models(df):
                sel = df.filter((pl.col("model") == m) & (pl.col("noise") == name) & (pl.col("subset") == subset))
                if sel.height == 0:
                    continue
                r = sel.row(0, named=True)
                rows.append(
                    {
                        "sweep": sweep.label,
                        "level": f"{sweep.param} = {level:g}",
                        "setting": name,
                        "model": m,
                        **{k: r[k] for k in ("AT", "CT", "ADE", "FDE")},
                        "ADE dense": _value(df, m, name, "dense", "ADE"),
                        "scored": r["agents"],
                        **_detection_counts(df, m, name, subset),
                    }
                )
    return pl.DataFrame(rows) if rows else None


# ---- figures -------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _protocol_line(df: pl.DataFrame) -> str:
    protocol, steps, _ = protocol_of(df)
    return f"{protocol} protocol" + (f", H = {steps} steps" if steps else "")


def caption(df: pl.DataFrame, subset: str = "all", noises=None) -> str:
    """A figure's title lines under its title: the protocol, the horizon and the agents each point counts."""
    n = _counts(df, subset, noises=noises)
    dropped = f"{n['dropped: shared cell']} for a shared cell, {n['dropped: short future']} for a short future"
    return f"{_protocol_line(df)}\n{subset} agents: {n['scored']} scored; dropped {dropped}"


def plot_sweep(df: pl.DataFrame, path: str, subset: str = "all") -> bool:
    pts = sweep_points(df)
    if len(pts) < 2:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    xs = [100 * p for p, _ in pts]
    for m in _models(df):
        ys = [_value(df, m, name, subset, "ADE") for _, name in pts]
        ax.plot(xs, [float("nan") if y is None else y for y in ys], marker="o", label=m)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xticks(xs, [f"{x:g}" for x in xs], fontsize=8)
    ax.set_xlabel("identity-switch chance per track (%)")
    ax.set_ylabel(f"ADE (m), {subset} agents")
    names = [name for _, name in pts]
    ax.set_title(
        f"ADE under synthetic identity switches (one switched timestamp)\n{caption(df, subset, names)}", fontsize=9
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _bars(df: pl.DataFrame, path: str, groups: list[tuple[str, str, str]], title: str) -> bool:
    """Grouped bars: one group per model, one bar per (label, noise, subset); each label says its agent count."""
    models = _models(df)
    vals = [[_value(df, m, n, s, "ADE") for (_, n, s) in groups] for m in models]
    if not models or all(v is None for row in vals for v in row):
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    width = 0.8 / len(groups)
    for j, (label, noise, subset) in enumerate(groups):
        xs = [i + (j - (len(groups) - 1) / 2) * width for i in range(len(models))]
        n = _counts(df, subset, noises=[noise])["scored"]
        ax.bar(xs, [float("nan") if row[j] is None else row[j] for row in vals], width, label=f"{label} (n = {n})")
    ax.set_xticks(range(len(models)), models)
    ax.set_ylabel("ADE (m)")
    ax.set_title(f"{title}\n{_protocol_line(df)}; n: agents scored", fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def plot_subsets(df: pl.DataFrame, path: str, noise: str = "none") -> bool:
    groups = [
        ("v > 3 m/s", noise, "fast"),
        ("v > 3 m/s, r < 4 m", noise, "dense"),
        ("v > 3 m/s, r > 10 m", noise, "non-dense"),
    ]
    return _bars(df, path, groups, f"ADE by subset ({noise})")


def plot_modes(df: pl.DataFrame, path: str, p: float = 0.01) -> bool:
    from lyftprep.tracking.settings import idswitch_name

    groups = [("no noise", "none", "all")] + [
        (f"{100 * p:g} %, mode {mode}", idswitch_name(p, mode), "all") for mode in ("1", "2", "N")
    ]
    if not any(n in df["noise"].to_list() for _, n, _ in groups[1:]):
        return False
    return _bars(df, path, groups, f"ADE at {100 * p:g} % identity-switch chance, by mode")


def plot_trackers(df: pl.DataFrame, path: str) -> bool:
    trackers = sorted(n for n in df["noise"].unique().to_list() if n.startswith("tracker-"))
    if not trackers:
        return False
    groups = [("no noise", "none", "all")] + [(t, t, "all") for t in trackers]
    return _bars(df, path, groups, "ADE with a real tracker's identities")


def plot_perception(df: pl.DataFrame, path: str, subset: str = "all") -> bool:
    """ADE against the noise level, one panel per detection-noise sweep; each tick says how many scored agents
    had no present detection at that level."""
    sweeps = detection_sweeps(df)
    if not sweeps:
        return False
    plt = _pyplot()
    cols = min(2, len(sweeps))
    rows = -(-len(sweeps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows + 0.6), dpi=110, squeeze=False)
    models = _models(df)
    for ax, sweep in zip(axes.flat, sweeps, strict=False):
        xs = [level for level, _ in sweep.points]
        for m in models:
            ys = [_value(df, m, name, subset, "ADE") for _, name in sweep.points]
            ax.plot(xs, [float("nan") if y is None else y for y in ys], marker="o", label=m)
        missing = [_detection_counts(df, models[0], name, subset)["gt detection missing"] for _, name in sweep.points]
        ax.set_xticks(xs, [f"{x:g}\n({n} missed)" for x, n in zip(xs, missing, strict=True)], fontsize=7)
        ax.set_xlabel(sweep.level_label, fontsize=8)
        ax.set_ylabel(f"ADE (m), {subset} agents", fontsize=8)
        ax.set_title(f"{sweep.label}: {sweep.points[0][1]} → {sweep.points[-1][1]}", fontsize=8)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(sweeps) :]:
        ax.axis("off")
    axes.flat[0].legend(loc="best", fontsize=7)
    names = [name for s in sweeps for _, name in s.points]
    fig.suptitle(f"ADE under detection noise (missed: scored agents without a present detection)\n"
                 f"{caption(df, subset, names)}", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


@dataclass
class Section:
    """One part of a report: a heading, a table and/or a paragraph, and the figures (PNG paths) that go with it;
    the Markdown and the HTML page (:mod:`lyftprep.torch.report_html`) are rendered from the same sections."""

    heading: str
    table: pl.DataFrame | None = None
    text: str = ""
    figures: list[str] = field(default_factory=list)


PERCEPTION_HEADING = "Prediction under perception noise: error against the detection-noise level (metres)"
PERCEPTION_TEXT = (
    "One sweep per detection-noise family, built into the cache and evaluated like every other setting (the "
    "models trained on the dataset's identities; all agents). A sweep's 0 point is its level-0 setting, or the "
    "identity stage alone on the dataset's boxes (none, or the tracker). The scored agents are those of none "
    "under every setting; gt detection missing / duplicated: how many of them had no present detection of their "
    "own, or two (pipelines/PROTOCOL.md). Every subset's rows: results.csv."
)


def report_sections(df: pl.DataFrame, out_dir: str, prefix: str = "study_", modes_p: float = 0.01) -> list[Section]:
    """The report's sections (those whose settings were evaluated), with their figures written into ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    plots = {
        "sweep": ("noise_sweep", plot_sweep),
        "subsets": ("subsets", plot_subsets),
        "modes": ("modes", lambda d, path: plot_modes(d, path, modes_p)),
        "trackers": ("trackers", plot_trackers),
        "perception": ("perception_noise", plot_perception),
    }
    specs = [
        ("Noise-free comparison (metres; the paper's Table 1)", noise_free_table(df), None),
        ("Subsets, noise-free (ADE, metres; the paper's Fig. 4)", subsets_table(df), "subsets"),
        (
            "Identity-switch sweep, one switched timestamp (ADE, metres, all agents; the paper's Fig. 5)",
            sweep_table(df),
            "sweep",
        ),
        (
            f"Switch modes at {100 * modes_p:g} % (ADE, metres, all agents; the paper's Fig. 6, at 1 %)",
            modes_table(df, modes_p),
            "modes",
        ),
        ("Real tracker (metres; the paper's Table 2 and Fig. 7)", tracker_table(df), "trackers"),
        (PERCEPTION_HEADING, perception_table(df), "perception"),
    ]
    figures = {}
    for key, (name, fn) in plots.items():
        path = os.path.join(out_dir, f"{prefix}{name}.png")
        if fn(df, path):
            figures[key] = path
    texts = {PERCEPTION_HEADING: PERCEPTION_TEXT}
    sections = [Section(h, table, texts.get(h, ""), [figures.pop(k)] if k in figures else []) for h, table, k in specs
                if table is not None]  # fmt: skip
    if figures:  # a figure whose table was left out still belongs to the report
        sections.append(Section("Figures", figures=list(figures.values())))
    return sections


def sections_markdown(sections: Sequence[Section]) -> list[str]:
    """The Markdown lines of ``sections`` (tables and text; the figures are files beside the report)."""
    parts = []
    for sec in sections:
        if sec.table is None and not sec.text:
            continue
        parts += [f"## {sec.heading}", ""]
        if sec.text:
            parts += [sec.text, ""]
        if sec.table is not None:
            parts += [markdown_table(sec.table), ""]
    return parts


def write_report(
    df: pl.DataFrame, out_dir: str, prefix: str = "study_", title: str = "Study results", modes_p: float = 0.01
) -> tuple[str, list[str]]:
    """The Markdown report text and the PNG paths written into ``out_dir``."""
    sections = report_sections(df, out_dir, prefix, modes_p)
    return report_markdown(title, df, sections), [p for sec in sections for p in sec.figures]


def report_markdown(title: str, df: pl.DataFrame, sections: Sequence[Section]) -> str:
    """The Markdown report: the title, the protocol paragraph of ``df``, the sections."""
    return "\n".join([f"# {title}", "", protocol_text(df), "", *sections_markdown(sections)])


def results_json(df: pl.DataFrame) -> dict:
    """The results as one JSON document: the protocol (name, horizon, the sentence of the report) and every row
    (each with its agent counts)."""
    protocol, steps, seconds = protocol_of(df)
    head = {"protocol": protocol, "horizon_steps": steps, "horizon_s": seconds, "description": protocol_text(df)}
    return {**head, "rows": df.with_columns(pl.col(pl.Float64).fill_nan(None)).to_dicts()}


def write_json(df: pl.DataFrame, path: str) -> None:
    import json

    with open(path, "w") as fh:
        json.dump(results_json(df), fh, indent=1, allow_nan=False, default=str)
        fh.write("\n")


def write_results(df: pl.DataFrame, path: str) -> None:
    """An evaluation table as CSV, JSON (``.json``) or Markdown (``.md``, opening with the protocol)."""
    if path.endswith(".json"):
        write_json(df, path)
    elif path.endswith(".md"):
        with open(path, "w") as fh:
            fh.write(protocol_text(df) + "\n\n" + markdown_table(df) + "\n")
    else:
        df.write_csv(path)


# the reports' tracking table (issue 26 added MOTP and HOTA with its detection / association parts)
TRACKING_COLUMNS = (
    *("noise", "num_objects", "num_switches", "num_fragmentations"),
    *("mota", "motp_m", "idf1", "hota", "deta", "assa"),
)


def source_scenes(cat, source: str | None) -> list:
    """The scenes of a catalog source that its shards are built from (exclusions and ``max_scenes`` applied)."""
    from lyftprep.io import open_store
    from lyftprep.pipeline.inputs import resolve_inputs

    name = cat.source_name(source)
    src = cat.config.source(name)
    inputs = resolve_inputs(cat.cache, src, generate=False)
    if inputs is None:
        raise FileNotFoundError(f"source {name!r} has no generated inputs")
    store = open_store(inputs.store)
    scene_ids = [i for i in range(store.n_scenes) if i not in src.exclude_scenes][: src.max_scenes]
    return [store.read_scene(i) for i in scene_ids]


# the "tracking under perception noise" table: tracking scores and the ground-truth agents left without (or with
# two) present detections (pipelines/PROTOCOL.md)
PERCEPTION_COLUMNS = (
    *("noise", "mota", "motp_m", "idf1", "hota", "deta", "assa", "num_switches", "num_fragmentations"),
    *("gt_agent_rows", "gt_detection_missing", "gt_detection_duplicated"),
)


def perception_scores(cat, source: str | None, names: Sequence[str]) -> pl.DataFrame:
    """Detection-noise compositions run directly on a source's scenes (``composition.score_compositions``, the
    catalog's noise seed and ``noise_hooks``), scored as tracking; a catalog that declares one also builds it."""
    from lyftprep.tracking.composition import score_compositions

    scenes = source_scenes(cat, source)
    rows = score_compositions(scenes, names, seed=cat.config.noise_seed, hooks=cat.config.noise_hooks)
    df = pl.DataFrame([{k: r[k] for k in PERCEPTION_COLUMNS} for r in rows])
    return df.with_columns(pl.lit(len(scenes)).alias("scenes"))


def tracking_scores(cat, source: str | None, settings: Sequence[str]) -> pl.DataFrame:
    """CLEAR-MOT / IDF1 / HOTA of each setting's cached identities against the dataset's: an identity setting's
    tracks table per agent row (``score_settings``), a detection-noise setting's stored noisy rows as detections
    (``composition.score_noisy_rows``, the same scores as running it on the scenes), in the order given."""
    import numpy as np

    from lyftprep.tracking.composition import COVERAGE_KEYS, NoisyRows, score_noisy_rows
    from lyftprep.tracking.scoring import combine, score_settings
    from lyftprep.tracking.settings import Identities

    name = cat.source_name(source)
    scenes = source_scenes(cat, name)
    tables = {s: cat.tracks(name, s) for s in settings}

    def identities(scene, setting):
        t = tables[setting.name]
        lo = scene.agent_row0
        rows = t.filter((pl.col("agent_row") >= lo) & (pl.col("agent_row") < lo + scene.n_agents)).sort("agent_row")
        if rows.height != scene.n_agents:
            raise ValueError(f"tracks table of {setting.name!r} has {rows.height} rows for scene {scene.scene_index}")
        return Identities(rows["track_id"].to_numpy(), np.asarray(rows["confirmed"].to_numpy(), dtype=bool), {})

    def detection_row(setting) -> dict:
        per_scene = []
        # one pass over the table, not one filter of it per scene (a source has up to ~16k scenes)
        by_scene = tables[setting.name].partition_by("scene_index", as_dict=True)
        empty = tables[setting.name].clear()
        for scene in scenes:
            t = by_scene.get((scene.scene_index,), empty)
            agent_row = t["agent_row"].to_numpy()
            rows = NoisyRows(
                frame=t["frame_index"].to_numpy().astype(np.int64),
                track_id=t["track_id"].to_numpy(),
                confirmed=t["confirmed"].to_numpy().astype(bool),
                xy=np.stack([t["x_m"].to_numpy(), t["y_m"].to_numpy()], axis=1),
                label_pass=t["label_pass"].to_numpy().astype(bool),
                source_row=np.where(agent_row >= 0, agent_row - scene.agent_row0, -1),
            )
            per_scene.append(score_noisy_rows(scene, rows, setting.label_threshold))
        coverage = {k: sum(r[k] for r in per_scene) for k in COVERAGE_KEYS}
        return {"noise": setting.name, **combine(per_scene), **coverage}

    frames = []
    for s in settings:
        setting = cat.config.setting(s)
        if setting.kind == "detection":
            frames.append(pl.DataFrame([detection_row(setting)]))
        else:
            frames.append(score_settings(scenes, [setting], identities=identities, per_scene=False).drop("scene_index"))
    return pl.concat(frames, how="diagonal_relaxed") if frames else pl.DataFrame()


# ---- training under noise: the train-setting × eval-setting matrix ----------------------------------------------
TRAIN_NOISE = "train_noise"  # result column: the identities the row's model was trained on
MATRIX_METRICS = ("ADE", "FDE", "AT", "CT")


def train_settings(df: pl.DataFrame) -> list[str]:
    """The training settings of a results frame, ``none`` first (rows without the column: trained on ``none``)."""
    if TRAIN_NOISE not in df.columns:
        return ["none"]
    found = df[TRAIN_NOISE].unique(maintain_order=True).to_list()
    return sorted(found, key=lambda n: (n != "none", n))


def matrix_cells(df: pl.DataFrame, metric: str = "ADE", subset: str = "all") -> dict[tuple[str, str, str], float]:
    """(model, train setting, eval setting) → ``metric`` on ``subset``, one cell per evaluated pair."""
    if TRAIN_NOISE not in df.columns:
        df = df.with_columns(pl.lit("none").alias(TRAIN_NOISE))
    sel = df.filter(pl.col("subset") == subset)
    cells = {}
    for r in sel.select("model", TRAIN_NOISE, "noise", metric).iter_rows():
        key = (r[0], r[1], r[2])
        if key in cells:
            raise ValueError(f"results hold two rows for model {r[0]!r} trained on {r[1]!r}, evaluated on {r[2]!r}")
        cells[key] = float(r[3]) if r[3] is not None else float("nan")
    return cells


def _matrix_models(df: pl.DataFrame) -> list[str]:
    """The models trained on more than one setting (the others have a one-row matrix: nothing to compare)."""
    if TRAIN_NOISE not in df.columns:
        return []
    n = df.group_by("model").agg(pl.col(TRAIN_NOISE).n_unique().alias("k"))
    many = set(n.filter(pl.col("k") > 1)["model"].to_list())
    return [m for m in _models(df) if m in many]


def train_eval_table(df: pl.DataFrame, metric: str = "ADE", subset: str = "all") -> pl.DataFrame | None:
    """One row per (model, train setting), one column per eval setting: ``metric`` (metres) on ``subset``; only
    models trained on more than one setting. None when there are none."""
    models = _matrix_models(df)
    if not models:
        return None
    cells = matrix_cells(df, metric, subset)
    evals = df["noise"].unique(maintain_order=True).to_list()
    rows = []
    for m in models:
        for tr in train_settings(df.filter(pl.col("model") == m)):
            row = {"model": m, "trained on": tr}
            row.update({ev: cells.get((m, tr, ev)) for ev in evals})
            rows.append(row)
    return pl.DataFrame(rows, schema={"model": pl.String, "trained on": pl.String, **dict.fromkeys(evals, pl.Float64)})


def plot_train_eval(df: pl.DataFrame, path: str, metric: str = "ADE", subset: str = "all") -> bool:
    """Heat maps, one per model: train setting (rows) × eval setting (columns), ``metric`` written in each cell."""
    table = train_eval_table(df, metric, subset)
    if table is None:
        return False
    import numpy as np

    plt = _pyplot()
    models = table["model"].unique(maintain_order=True).to_list()
    evals = table.columns[2:]
    n_train = max(table.filter(pl.col("model") == m).height for m in models)
    fig, axes = plt.subplots(
        len(models), 1, figsize=(max(6.4, 0.75 * len(evals) + 2.5), 1.0 + (0.5 * n_train + 1.3) * len(models)),
        dpi=120, squeeze=False,
    )  # fmt: skip
    for ax, m in zip(axes[:, 0], models, strict=True):
        sub = table.filter(pl.col("model") == m)
        vals = sub.select(evals).to_numpy().astype(float)
        im = ax.imshow(vals, aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(evals)), evals, rotation=40, ha="right", fontsize=7)
        ax.set_yticks(range(sub.height), sub["trained on"].to_list(), fontsize=8)
        for (i, j), v in np.ndenumerate(vals):
            if v == v:
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6, color="w")
        ax.set_title(f"{m}: {metric} (m), {subset} agents", fontsize=9)
        ax.set_ylabel("trained on", fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.03)
    axes[-1, 0].set_xlabel("evaluated on", fontsize=8)
    fig.suptitle(f"Training under noise\n{_protocol_line(df)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def train_eval_sections(df: pl.DataFrame, out_dir: str, prefix: str = "study_", subset: str = "all") -> list[Section]:
    """The matrix as report sections: one table per metric (the first with the figure); none without a model
    trained on several settings."""
    if not _matrix_models(df):
        return []
    path = os.path.join(out_dir, f"{prefix}train_eval.png")
    os.makedirs(out_dir, exist_ok=True)
    figures = [path] if plot_train_eval(df, path, subset=subset) else []
    counts = _counts(df, subset)
    text = (
        "Rows: the identities a track-based model was trained on; columns: the setting it is evaluated on "
        f"({subset} agents; scored {counts['scored']}, dropped {counts['dropped: shared cell']} for a shared "
        f"cell, {counts['dropped: short future']} for a short future)."
    )
    out = []
    for i, metric in enumerate(MATRIX_METRICS):
        out.append(
            Section(
                f"Training under noise: {metric} (metres), train setting × eval setting",
                train_eval_table(df, metric, subset),
                text=text if i == 0 else "",
                figures=figures if i == 0 else [],
            )
        )
    return out
