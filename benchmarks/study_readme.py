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
    """Noise-free scores per model, the identity-switch sweep's ends and the real trackers, as sentences."""
    from lyftprep.torch.report import _counts, _models, _value, sweep_points

    df = _frame(doc)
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
    return "\n".join(out)


def with_summary(readme: str, path: Path = RESULTS_JSON) -> str:
    """``readme`` with the study block rendered from ``path``."""
    start, end = MARKERS
    i, j = readme.find(start), readme.find(end)
    if i < 0 or j < i:
        raise ValueError(f"README.md has no {start!r} … {end!r} markers")
    text = summary(json.loads(path.read_text())) if path.is_file() else f"Not rendered: no `{path.relative_to(REPO)}`."
    return readme[: i + len(start)] + "\n" + text + "\n" + readme[j:]
