"""The README's figures of the small study, rendered from its committed ``results.json`` (never typed).

``lyftprep train --study pipelines/study.yaml --small`` writes ``runs/study-small/results.json``
(:func:`lyftprep.torch.report.write_json`); a copy of it is committed as ``docs/study_small/results.json`` and
``python -m benchmarks.run --render`` writes the sentences between the README's ``study:small`` markers from it.
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from benchmarks import REPO

RESULTS_JSON = REPO / "docs" / "study_small" / "results.json"
MARKERS = ("<!-- study:small (rendered by python -m benchmarks.run --render from docs/study_small/results.json) -->",
           "<!-- /study:small -->")  # fmt: skip


def _frame(doc: dict) -> pl.DataFrame:
    return pl.DataFrame(doc["rows"], infer_schema_length=None)


def summary(doc: dict) -> str:
    """Noise-free scores per model, the identity-switch sweep's ends, the real trackers, each detection-noise
    sweep's ends and the train × eval matrix on the training settings, as sentences."""
    from lyftprep.torch.report import TRAIN_NOISE, _counts, _models, _value, sweep_points

    full = _frame(doc)
    df = full.filter(pl.col(TRAIN_NOISE) == "none") if TRAIN_NOISE in full.columns else full  # the paper's tables
    models = _models(df)
    counts = _counts(df, "all", models, ["none"])
    scores = "; ".join(
        f"{m} " + " / ".join(f"{_value(df, m, 'none', 'all', k):.3f}" for k in ("AT", "CT", "ADE", "FDE"))
        for m in models
        if _value(df, m, "none", "all", "ADE") is not None
    )
    out = [
        f"Noise-free, on `val`, {doc['protocol']} protocol (H = {doc['horizon_steps']} steps; AT / CT / ADE / FDE, "
        f"m; {counts['scored']} agents scored, {counts['dropped: shared cell']} dropped for a shared cell, "
        f"{counts['dropped: short future']} for a short future): {scores}."
    ]
    pts = sweep_points(df)
    if len(pts) >= 2:
        (p0, lo), (p1, hi) = pts[0], pts[-1]
        ends = "; ".join(
            f"{m} {_value(df, m, lo, 'all', 'ADE'):.3f} → {_value(df, m, hi, 'all', 'ADE'):.3f}"
            for m in models
            if _value(df, m, lo, "all", "ADE") is not None and _value(df, m, hi, "all", "ADE") is not None
        )
        out.append(f"ADE from {100 * p0:g} % to {100 * p1:g} % identity-switch chance per track ({lo} → {hi}): {ends}.")
    trackers = sorted(n for n in df["noise"].unique().to_list() if n.startswith("tracker-"))
    for name in trackers:
        cells = "; ".join(
            f"{m} {_value(df, m, name, 'all', 'ADE'):.3f}"
            for m in models
            if _value(df, m, name, "all", "ADE") is not None
        )
        out.append(f"ADE with the real tracker `{name}`: {cells}.")
    out += _detection_sentences(df, models) + _matrix_sentences(full)
    return "\n".join(out)


def _detection_sentences(df: pl.DataFrame, models: list[str]) -> list[str]:
    """One sentence per detection-noise sweep: its ends per model and the scored agents left without a detection."""
    from lyftprep.torch.report import _detection_counts, _value, detection_sweeps

    out = []
    for sweep in detection_sweeps(df):
        (x0, lo), (x1, hi) = sweep.points[0], sweep.points[-1]
        ends = "; ".join(
            f"{m} {_value(df, m, lo, 'all', 'ADE'):.3f} → {_value(df, m, hi, 'all', 'ADE'):.3f}"
            for m in models
            if _value(df, m, lo, "all", "ADE") is not None and _value(df, m, hi, "all", "ADE") is not None
        )
        missed = [_detection_counts(df, models[0], n, "all")["gt detection missing"] for n in (lo, hi)]
        out.append(
            f"ADE under detection noise, {sweep.label} ({sweep.param} {x0:g} → {x1:g}: {lo} → {hi}; scored agents "
            f"without a present detection {missed[0]} → {missed[1]}): {ends}."
        )
    return out


def _matrix_sentences(df: pl.DataFrame) -> list[str]:
    """Per model trained on several settings: its ADE (all agents) under each training setting, per training."""
    from lyftprep.torch.report import _matrix_models, matrix_cells, train_settings

    out = []
    cells = matrix_cells(df, "ADE")
    for m in _matrix_models(df):
        trained = train_settings(df.filter(pl.col("model") == m))
        rows = "; ".join(
            f"trained on `{tr}` " + " / ".join(f"{cells[(m, tr, ev)]:.3f}" for ev in trained if (m, tr, ev) in cells)
            for tr in trained
        )
        out.append(f"Training under noise, {m} (ADE evaluated on {' / '.join(f'`{t}`' for t in trained)}): {rows}.")
    return out


def with_summary(readme: str, path: Path = RESULTS_JSON) -> str:
    """``readme`` with the study block rendered from ``path``."""
    start, end = MARKERS
    i, j = readme.find(start), readme.find(end)
    if i < 0 or j < i:
        raise ValueError(f"README.md has no {start!r} … {end!r} markers")
    text = summary(json.loads(path.read_text())) if path.is_file() else f"Not rendered: no `{path.relative_to(REPO)}`."
    return readme[: i + len(start)] + "\n" + text + "\n" + readme[j:]
