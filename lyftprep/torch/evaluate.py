"""Evaluation: a trained model on any source, noise setting and subset → AT, CT, ADE, FDE (metres).

Scored agents: those that own their output cell (``cell_rank == 0``: the grid holds one prediction per cell) and
have at least one available future step. Metrics are per agent over its available steps, then averaged over the
agents of a subset. The study's subsets (STUDY.md §2; the paper's §4.2) are agent-index queries:
``fast`` speed > 3 m/s; ``dense`` fast and nearest neighbour closer than 4 m; ``non-dense`` fast and nearest
neighbour farther than 10 m (speed and nearest-neighbour distance are from dataset identities, so a subset
holds the same agents under every noise setting).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
import polars as pl
import torch

from lyftprep.torch.dataset import ShardDataset
from lyftprep.torch.loss import agent_errors, eval_agents
from lyftprep.torch.models import gather_agents, to_device

# name → agent-index WHERE expression (None: every scored agent)
STUDY_SUBSETS: dict[str, str | None] = {
    "all": None,
    "fast": "speed_mps > 3",
    "dense": "speed_mps > 3 and nn_dist_m < 4",
    "non-dense": "speed_mps > 3 and nn_dist_m > 10",
}
MODEL_NAMES = {"trackfree": "track-free CNN", "trackbased": "track-based CNN", "hybrid": "hybrid CNN-LSTM"}
METRICS = ("at", "ct", "ade", "fde")


@torch.no_grad()
def agent_table(
    model,
    ds: ShardDataset,
    batch_size: int = 8,
    workers: int = 0,
    device: torch.device | str = "cpu",
) -> pl.DataFrame:
    """One row per scored agent: sample_id, agent_index, at, ct, ade, fde, steps, and one bool per subset."""
    from lyftprep.torch.train import make_loader

    model.eval()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("sample_id", "agent_index", *METRICS, "steps")}
    subset_cols = [f"subset_{n}" for n in ds.subset_names]
    for c in subset_cols:
        cols[c] = []
    loader = make_loader(ds, batch_size, None, workers)
    for batch in loader:
        batch = to_device(batch, device)
        pred = gather_agents(model(batch), batch["agents_cell"])
        scored = eval_agents(batch)
        bi, ai = torch.nonzero(scored, as_tuple=True)
        if bi.numel() == 0:
            continue
        err = agent_errors(pred[bi, ai][..., :2], batch["targets"][bi, ai], batch["targets_yaw"][bi, ai],
                           batch["targets_avail"][bi, ai])  # fmt: skip
        cols["sample_id"].append(batch["sample_id"][bi].cpu().numpy())
        cols["agent_index"].append(ai.cpu().numpy())
        for k in (*METRICS, "steps"):
            cols[k].append(err[k].cpu().numpy())
        for c in subset_cols:
            cols[c].append(batch[c][bi, ai].cpu().numpy())
    if hasattr(loader, "close"):
        loader.close()
    data = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    schema = {"sample_id": pl.Int64, "agent_index": pl.Int32, **{k: pl.Float64 for k in (*METRICS, "steps")}}
    schema.update({c: pl.Boolean for c in subset_cols})
    return pl.DataFrame({k: data[k] for k in schema}, schema=schema)


def summarise(agents: pl.DataFrame, subsets: Sequence[str]) -> list[dict]:
    """Per subset: the number of scored agents and the mean of each metric over them."""
    rows = []
    for name in subsets:
        col = f"subset_{name}"
        sel = agents if col not in agents.columns else agents.filter(pl.col(col))
        row = {"subset": name, "agents": sel.height}
        for k in METRICS:
            row[k.upper()] = float(sel[k].mean()) if sel.height else float("nan")
        rows.append(row)
    return rows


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
    compact: bool | None = None,
    model_name: str | None = None,
    per_agent_dir: str | None = None,
    log=print,
) -> pl.DataFrame:
    """Score ``checkpoint`` under each noise setting: one row per (noise, subset).

    ``catalog`` defaults to the one the model was trained with; ``source`` to the training source.
    ``per_agent_dir``: also write each setting's per-agent errors there (Parquet) for other breakdowns.
    """
    from lyftprep.errors import BadInputError
    from lyftprep.torch.train import load_checkpoint, model_from_checkpoint, open_catalog, select_device

    dev = select_device(device)
    state = load_checkpoint(checkpoint)
    model = model_from_checkpoint(state, dev)
    spec = model.spec
    data = state["data"]
    if cache is None and catalog is None:
        cache = state["config"].get("cache")  # the training run's catalog and cache
    cat = open_catalog(catalog or data["catalog"], cache)
    params = cat.config.features
    for key in ("history_steps", "future_steps", "output_grid"):
        if getattr(params, key) != getattr(spec, key):
            raise BadInputError(
                f"catalog '{cat.path}', key 'features.{key}'",
                f"{getattr(params, key)} but checkpoint '{checkpoint}' was trained with {getattr(spec, key)}",
            )
    subsets = dict(STUDY_SUBSETS if subsets is None else subsets)
    queries = {k: v for k, v in subsets.items() if v}
    compact = (spec.inputs == "trackbased") if compact is None else compact
    name = model_name or MODEL_NAMES[spec.inputs]
    rows = []
    for setting in noise:
        t0 = time.perf_counter()
        ds = ShardDataset(cat, source or data["source"], setting, inputs=spec.inputs, compact=compact, subsets=queries)
        agents = agent_table(model, ds, batch_size, workers, dev)
        if per_agent_dir:
            import os

            os.makedirs(per_agent_dir, exist_ok=True)
            agents.write_parquet(os.path.join(per_agent_dir, f"{setting}.parquet"))
        for row in summarise(agents, list(subsets)):
            rows.append({"model": name, "inputs": spec.inputs, "source": ds.source, "noise": setting, **row})
        all_row = rows[-len(subsets)]
        log(
            f"  {name} on {ds.source}/{setting}: {len(ds)} samples, {all_row['agents']} agents, "
            f"ADE {all_row['ADE']:.3f} m ({time.perf_counter() - t0:.1f} s)"
        )
    return pl.DataFrame(rows)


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
