"""Evaluation: a trained model on any source, noise setting and subset → AT, CT, ADE, FDE (metres).

Which agents are scored and over which steps is the protocol's (:mod:`lyftprep.torch.protocol`,
pipelines/PROTOCOL.md): by default the paper's (agents with all H future steps, FDE at step H); ``available``
keeps lyftprep's earlier rule (any future step, FDE at the last available one). Every real agent is accounted
for: each row counts the scored agents and those dropped for a shared output cell or a short future. A model is
not scored on the source it was trained on unless that is asked for (``allow_train_source``). Metrics are per
agent, then averaged over the agents of a subset. The study's subsets (STUDY.md §2; the paper's §4.2) are
agent-index queries: ``fast`` speed > 3 m/s; ``dense`` fast and nearest neighbour closer than 4 m; ``non-dense``
fast and nearest neighbour farther than 10 m (speed and nearest-neighbour distance are from dataset identities, so
a subset holds the same agents under every noise setting).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence

import numpy as np
import polars as pl
import torch

from lyftprep.torch.dataset import ShardDataset
from lyftprep.torch.loss import agent_errors
from lyftprep.torch.models import gather_agents, to_device
from lyftprep.torch.protocol import (
    DEFAULT_PROTOCOL,
    PADDING,
    SCORED,
    STATUS_NAMES,
    agent_status,
    check_protocol,
    scoring_source,
)

# name → agent-index WHERE expression (None: every scored agent)
STUDY_SUBSETS: dict[str, str | None] = {
    "all": None,
    "fast": "speed_mps > 3",
    "dense": "speed_mps > 3 and nn_dist_m < 4",
    "non-dense": "speed_mps > 3 and nn_dist_m > 10",
}
MODEL_NAMES = {"trackfree": "track-free CNN", "trackbased": "track-based CNN", "hybrid": "hybrid CNN-LSTM"}
METRICS = ("at", "ct", "ade", "fde")


def score_batch(pred_xy: torch.Tensor, batch: dict, protocol: str = DEFAULT_PROTOCOL) -> dict[str, torch.Tensor]:
    """Every real agent of a collated batch under ``protocol``: (N,) ``batch_index``, ``agent_index``, ``status``,
    ``future_steps`` (available), ``steps`` (scored) and ``at``, ``ct``, ``ade``, ``fde`` (NaN unless scored).

    ``pred_xy`` (B, A, H, 2): each agent's predicted offsets (``gather_agents(...)[..., :2]``)."""
    status = agent_status(batch, protocol)
    bi, ai = torch.nonzero(status != PADDING, as_tuple=True)
    st = status[bi, ai]
    avail = batch["targets_avail"][bi, ai]
    scored_steps = avail & (st == SCORED)[:, None]
    err = agent_errors(pred_xy[bi, ai], batch["targets"][bi, ai], batch["targets_yaw"][bi, ai], scored_steps)
    return {"batch_index": bi, "agent_index": ai, "status": st, "future_steps": avail.sum(-1), **err}


def _agent_frame(cols: dict[str, list[np.ndarray]], subset_cols: list[str]) -> pl.DataFrame:
    data = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    schema = {"sample_id": pl.Int64, "agent_index": pl.Int32, "status": pl.Int8, "future_steps": pl.Int32}
    schema.update({k: pl.Float64 for k in (*METRICS, "steps")})
    schema.update({c: pl.Boolean for c in subset_cols})
    df = pl.DataFrame({k: data[k] for k in schema}, schema=schema)
    names = pl.col("status").replace_strict(STATUS_NAMES, return_dtype=pl.String)
    return df.with_columns(names, *(pl.col(k).fill_nan(None) for k in METRICS))


@torch.no_grad()
def agent_table(
    model,
    ds: ShardDataset,
    protocol: str = DEFAULT_PROTOCOL,
    batch_size: int = 8,
    workers: int = 0,
    device: torch.device | str = "cpu",
    catalog=None,
) -> pl.DataFrame:
    """One row per real agent: sample_id, agent_index, status (scored | shared_cell | short_future),
    future_steps, steps, at, ct, ade, fde (null unless scored), and one bool per subset. ``catalog`` (``ds``'s):
    on an object-store cache, the shards are fetched ahead of the readers in the order they are read."""
    from lyftprep.torch.train import make_loader

    model.eval()
    subset_cols = [f"subset_{n}" for n in ds.subset_names]
    keys = ("sample_id", "agent_index", "status", "future_steps", *METRICS, "steps", *subset_cols)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    # in order (no padding: batch_size 1), each shard read once; from a bucket prefetched in that order
    order = range(len(ds)) if catalog is None else ds.epoch_sampler(1, shuffle=False)
    loader = make_loader(ds, batch_size, order, workers)
    try:
        for batch in loader:
            batch = to_device(batch, device)
            pred = gather_agents(model(batch), batch["agents_cell"])
            rows = score_batch(pred[..., :2], batch, protocol)
            bi, ai = rows.pop("batch_index"), rows.pop("agent_index")
            cols["sample_id"].append(batch["sample_id"][bi].cpu().numpy())
            cols["agent_index"].append(ai.cpu().numpy())
            for k, v in rows.items():
                cols[k].append(v.cpu().numpy())
            for c in subset_cols:
                cols[c].append(batch[c][bi, ai].cpu().numpy())
    finally:
        if hasattr(order, "stop"):
            order.stop()
        if hasattr(loader, "close"):
            loader.close()
    return _agent_frame(cols, subset_cols)


def with_present_detections(agents: pl.DataFrame, cat, source: str, setting: str) -> pl.DataFrame:
    """``agents`` with each agent's own present detections under ``setting`` (``present_detections``; exactly 1
    under a setting that keeps the dataset's boxes): what the missing / duplicated counts of a row count."""
    if cat.config.setting(setting).kind != "detection":
        return agents.with_columns(pl.lit(1, dtype=pl.Int16).alias("present_detections"))
    present = cat.agents(source=source, noise=setting).select("sample_id", "agent_index", "present_detections")
    return agents.join(present, on=["sample_id", "agent_index"], how="left", maintain_order="left")


def summarise(agents: pl.DataFrame, subsets: Sequence[str]) -> list[dict]:
    """Per subset: the scored agents (``agents``), those dropped for a shared cell or a short future, and the
    mean of each metric over the scored ones."""
    rows = []
    for name in subsets:
        col = f"subset_{name}"
        sel = agents if col not in agents.columns else agents.filter(pl.col(col))
        scored = sel.filter(pl.col("status") == "scored")
        row = {"subset": name, "agents": scored.height}
        for status in ("shared_cell", "short_future"):
            row[f"dropped_{status}"] = sel.filter(pl.col("status") == status).height
        if "present_detections" in scored.columns:  # pipelines/PROTOCOL.md: scored all the same, and counted
            row["gt_detection_missing"] = scored.filter(pl.col("present_detections") == 0).height
            row["gt_detection_duplicated"] = scored.filter(pl.col("present_detections") > 1).height
        for k in METRICS:
            row[k.upper()] = float(scored[k].mean()) if scored.height else float("nan")
        rows.append(row)
    return rows


def _check_features(cat, spec, checkpoint: str) -> None:
    """The catalog's samples must have the shapes the model was trained on."""
    from lyftprep.errors import BadInputError

    params = cat.config.features
    for key in ("history_steps", "future_steps", "output_grid"):
        if getattr(params, key) != getattr(spec, key):
            raise BadInputError(
                f"catalog '{cat.path}', key 'features.{key}'",
                f"{getattr(params, key)} but checkpoint '{checkpoint}' was trained with {getattr(spec, key)}",
            )


def trained_on(data: dict) -> tuple[str, str, str | None]:
    """(catalog, source, origin) a checkpoint's model was trained on (origin None in older checkpoints)."""
    return data["catalog"], data["source"], data.get("origin")


def open_for_scoring(
    checkpoint: str, catalog: str | None, cache: str | None, source: str | None, allow_train_source: bool, device: str
):
    """(model, catalog, source name, device): ``checkpoint``'s model, the catalog it is scored on (default: its
    training run's, with that run's cache), checked to hold samples of the model's shapes, and the source."""
    from lyftprep.torch.train import load_checkpoint, model_from_checkpoint, open_catalog, select_device

    dev = select_device(device)
    state = load_checkpoint(checkpoint)
    model = model_from_checkpoint(state, dev)
    data = state["data"]
    if cache is None and catalog is None:
        cache = state["config"].get("cache")  # the training run's catalog and cache
    cat = open_catalog(catalog or data["catalog"], cache)
    _check_features(cat, model.spec, checkpoint)
    return model, cat, scoring_source(cat.config, trained_on(data), source, allow_train_source), dev


def evaluate(
    checkpoint: str,
    noise: Sequence[str],
    subsets: Mapping[str, str | None] | None = None,
    catalog: str | None = None,
    cache: str | None = None,
    source: str | None = None,
    batch_size: int = 8,
    workers: int = 0,
    device: str = "auto",
    compact: bool = True,
    model_name: str | None = None,
    per_agent_dir: str | None = None,
    protocol: str = DEFAULT_PROTOCOL,
    allow_train_source: bool = False,
    log=print,
) -> pl.DataFrame:
    """Score ``checkpoint`` under each noise setting: one row per (noise, subset), with the protocol, the horizon
    and the agent counts (scored, dropped for a shared cell, dropped for a short future).

    ``catalog`` defaults to the one the model was trained with; ``source`` to its only validation-split source.
    The training source is refused unless ``allow_train_source``. ``per_agent_dir``: also write each setting's
    per-agent table (every real agent with its status) there (Parquet) for other breakdowns.
    """
    check_protocol(protocol, "option 'protocol'")
    model, cat, source, dev = open_for_scoring(checkpoint, catalog, cache, source, allow_train_source, device)
    spec = model.spec
    params = cat.config.features
    fixed = {
        "model": model_name or MODEL_NAMES[spec.inputs],
        "inputs": spec.inputs,
        "source": source,
        "split": cat.config.source(source).split,
        "protocol": protocol,
        "horizon_steps": params.future_steps,
        "horizon_s": round(params.future_steps * params.step_time_s, 6),
    }
    subsets = dict(STUDY_SUBSETS if subsets is None else subsets)
    queries = {k: v for k, v in subsets.items() if v}
    rows = []
    for setting in noise:
        t0 = time.perf_counter()
        ds = ShardDataset(cat, source, setting, inputs=spec.inputs, compact=compact, subsets=queries)
        agents = with_present_detections(agent_table(model, ds, protocol, batch_size, workers, dev, catalog=cat),
                                         cat, source, setting)  # fmt: skip
        if per_agent_dir:
            os.makedirs(per_agent_dir, exist_ok=True)
            agents.write_parquet(os.path.join(per_agent_dir, f"{setting}.parquet"))
        summary = summarise(agents, list(subsets))
        rows += [{**fixed, "noise": setting, **row} for row in summary]
        log(
            f"  {fixed['model']} on {source}/{setting} ({protocol} protocol): {len(ds)} samples, "
            f"{_counts_text(summary[0])}, ADE {summary[0]['ADE']:.3f} m ({time.perf_counter() - t0:.1f} s)"
        )
    return pl.DataFrame(rows)


def evaluate_lyft(
    checkpoint: str,
    noise: Sequence[str],
    catalog: str | None = None,
    cache: str | None = None,
    source: str | None = None,
    batch_size: int = 8,
    device: str = "auto",
    allow_train_source: bool = False,
    log=print,
) -> pl.DataFrame | None:
    """l5kit's metrics of ``checkpoint`` per noise setting when the scored source has a ``ground_truth:`` (a chopped
    set), else None: a table of its own, never merged with :func:`evaluate`'s (PROTOCOL.md, "Lyft evaluation")."""
    from lyftprep.torch.predict import lyft_table

    model, cat, source, dev = open_for_scoring(checkpoint, catalog, cache, source, allow_train_source, device)
    if cat.config.source(source).ground_truth is None:
        return None
    return lyft_table(model, cat, source, noise, batch_size, dev, log=log)


def _counts_text(row: dict) -> str:
    return (
        f"{row['agents']} agents scored ({row['dropped_shared_cell']} dropped for a shared cell, "
        f"{row['dropped_short_future']} for a short future)"
    )


def markdown_table(df: pl.DataFrame, floats: int = 3) -> str:
    """A Markdown table of a small frame (numbers to ``floats`` decimals)."""
    heads = df.columns
    lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    for row in df.iter_rows():
        cells = []
        for v in row:
            if isinstance(v, float):
                cells.append("–" if v != v else f"{v:.{floats}f}")
            else:
                cells.append("–" if v is None else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
