"""Predictions out: a trained model's trajectories for a source's agents as l5kit's prediction CSV.

Who gets a prediction (pipelines/PROTOCOL.md, "Lyft evaluation"): with a ``mask:`` source (a chopped set, the test
set), exactly the masked agents, in the mask's row order; otherwise every agent the protocol scores. A masked
agent's prediction is its output cell's: a cell owner's own, and for an agent that shares its cell with a nearer
one (``cell_rank > 0``) the same offsets, applied from its own centroid. A masked agent that is not in its sample
(centre outside the raster, or failing the label filter at the present frame) gets a zero offset at every step
(it stays where it is). Both kinds are counted. Offsets are world-frame metres from the agent's centroid at the
present frame: the model's BEV offsets rotated by the sample's ``world_from_bev``. One mode, confidence 1.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from lyftprep.errors import BadInputError
from lyftprep.evaluation.csv import Predictions, as_predictions, write_pred_csv
from lyftprep.torch.dataset import ShardDataset
from lyftprep.torch.models import gather_agents, to_device
from lyftprep.torch.protocol import DEFAULT_PROTOCOL, SCORED, agent_status, check_protocol


@dataclass
class Predicted:
    """What :func:`predict` wrote: the CSV, its rows and how each predicted agent got its trajectory."""

    path: str
    source: str
    noise: str
    agents: int
    counts: dict[str, int] = field(default_factory=dict)  # own_cell, shared_cell, not_in_sample
    masked: bool = False


@torch.no_grad()
def sample_predictions(model, ds: ShardDataset, batch_size: int = 8, device="cpu", protocol=DEFAULT_PROTOCOL):
    """Every real agent of ``ds``: sample_id, timestamp, track_id, cell_rank, status and its (H, 2) BEV offsets."""
    from lyftprep.torch.train import make_loader

    model.eval()
    keys = ("sample_id", "timestamp", "track_id", "cell_rank", "status")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (*keys, "pred")}
    for batch in make_loader(ds, batch_size, range(len(ds)), 0):
        batch = to_device(batch, device)
        pred = gather_agents(model(batch), batch["agents_cell"])[..., :2]
        status = agent_status(batch, protocol)
        bi, ai = torch.nonzero(batch["agents_mask"], as_tuple=True)
        cols["sample_id"].append(batch["sample_id"][bi].cpu().numpy())
        cols["timestamp"].append(batch["timestamp"][bi].cpu().numpy())
        cols["track_id"].append(batch["agents_track_id"][bi, ai].cpu().numpy())
        cols["cell_rank"].append(batch["agents_cell_rank"][bi, ai].cpu().numpy())
        cols["status"].append(status[bi, ai].cpu().numpy())
        cols["pred"].append(pred[bi, ai].double().cpu().numpy())
    h = ds.params.future_steps
    out = {k: (np.concatenate(v) if v else np.zeros(0, dtype=np.int64)) for k, v in cols.items() if k != "pred"}
    out["pred"] = np.concatenate(cols["pred"]) if cols["pred"] else np.zeros((0, h, 2))
    return {k: (v.astype(np.int64) if k != "pred" else v) for k, v in out.items()}


def to_world(pred_bev: np.ndarray, world_from_bev: np.ndarray) -> np.ndarray:
    """(N, H, 2) BEV offsets → world offsets with each row's (N, 3, 3) ``world_from_bev`` (rotation only)."""
    return np.einsum("nij,nhj->nhi", world_from_bev[:, :2, :2], pred_bev)


def source_predictions(
    model, cat, source: str, noise: str = "none", batch_size: int = 8, device="cpu", protocol=DEFAULT_PROTOCOL
) -> tuple[Predictions, dict[str, int]]:
    """The single-mode predictions of ``model`` for ``source``'s masked (or scored) agents, and how each masked
    agent got its trajectory (module docstring); in-memory, for :func:`predict` and for scoring in place."""
    from lyftprep.evaluation.masks import masked_agents, read_mask
    from lyftprep.io import open_store

    src = cat.config.source(source)
    ds = ShardDataset(cat, source, noise, inputs=model.spec.inputs, compact=True)
    got = sample_predictions(model, ds, batch_size, device, protocol)
    samples = cat.collect(cat.scan_samples(source).select("sample_id", "world_from_bev"), f"samples of '{source}'")
    wfb_of = dict(zip(samples["sample_id"].to_list(), samples["world_from_bev"].to_list()))
    wfb = np.asarray([wfb_of[int(s)] for s in got["sample_id"]], dtype=np.float64).reshape(-1, 3, 3)
    world = to_world(got["pred"], wfb) if got["pred"].size else got["pred"]
    h = ds.params.future_steps
    if src.mask is not None:
        store = open_store(src.store)
        wanted = masked_agents(store, read_mask(src.mask, store.n_agents, store.path))
        # the cell owner first where one identity appears twice in a frame
        order = np.lexsort((got["cell_rank"], got["track_id"], got["timestamp"]))
        keys = np.stack([got["timestamp"][order], got["track_id"][order]], axis=1)
        want = np.stack([wanted["timestamp"], wanted["track_id"]], axis=1)
        at = _lookup(keys, want)
        found = at >= 0
        coords = np.zeros((want.shape[0], h, 2))
        coords[found] = world[order[at[found]]]
        rank = np.where(found, got["cell_rank"][order[np.maximum(at, 0)]], -1)
        counts = {
            "own_cell": int((rank == 0).sum()),
            "shared_cell": int((rank > 0).sum()),
            "not_in_sample": int((~found).sum()),
        }
        ts, tid = wanted["timestamp"], wanted["track_id"]
    else:
        keep = got["status"] == SCORED
        ts, tid, coords = got["timestamp"][keep], got["track_id"][keep], world[keep]
        counts = {"own_cell": int(keep.sum())}
    if ts.size == 0:
        raise BadInputError(f"source '{source}'", "no agent to predict (an empty mask, or no scored agent)")
    return as_predictions(ts, tid, coords), counts


def predict(
    checkpoint: str,
    out: str,
    source: str | None = None,
    noise: str = "none",
    catalog: str | None = None,
    cache: str | None = None,
    batch_size: int = 8,
    device: str = "auto",
    protocol: str = DEFAULT_PROTOCOL,
    allow_train_source: bool = False,
    log: Callable[..., None] = print,
) -> Predicted:
    """Write ``out``: l5kit's prediction CSV of ``checkpoint`` on ``source`` under ``noise`` (module docstring)."""
    from lyftprep.torch.evaluate import open_for_scoring

    check_protocol(protocol, "option 'protocol'")
    model, cat, source, dev = open_for_scoring(checkpoint, catalog, cache, source, allow_train_source, device)
    pred, counts = source_predictions(model, cat, source, noise, batch_size, dev, protocol)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    write_pred_csv(out, pred.timestamp, pred.track_id, pred.coords[:, 0])
    result = Predicted(out, source, noise, len(pred), counts, cat.config.source(source).mask is not None)
    log(f"predicted {result.agents} agents of {source}/{noise} ({describe_counts(counts)}) into {out}")
    return result


def lyft_table(model, cat, source: str, noises, batch_size: int = 8, device="cpu", log=print):
    """One row per noise setting: l5kit's metrics of ``model`` on ``source`` against its ``ground_truth:``
    (scalars only: nll, rmse, ADE/FDE oracle and mean), with the agents and how they were predicted."""
    import polars as pl

    from lyftprep.evaluation.csv import read_gt_csv
    from lyftprep.evaluation.metrics import score

    src = cat.config.source(source)
    if src.ground_truth is None:
        raise BadInputError(f"source '{source}'", "has no 'ground_truth' (a chopped set's gt.csv) to score against")
    gt = read_gt_csv(src.ground_truth)
    rows = []
    for noise in noises:
        pred, counts = source_predictions(model, cat, source, noise, batch_size, device)
        m = score(gt, pred, gt_where=f"ground-truth file '{src.ground_truth}'", pred_where=f"predictions of '{source}'")
        rows.append(
            {
                "source": source,
                "noise": noise,
                "agents": len(pred),
                **{f"predicted_{k}": v for k, v in counts.items()},
                **{k: float(v) for k, v in m.items() if np.ndim(v) == 0},
            }
        )
        log(f"  Lyft metrics on {source}/{noise}: nll {rows[-1]['neg_multi_log_likelihood']:.2f}, "
            f"ADE {rows[-1]['average_displacement_error_oracle']:.3f} m ({describe_counts(counts)})")  # fmt: skip
    return pl.DataFrame(rows)


def describe_counts(counts: dict[str, int]) -> str:
    names = {"own_cell": "own cell", "shared_cell": "shared cell", "not_in_sample": "not in a sample (zero offsets)"}
    return ", ".join(f"{v} {names[k]}" for k, v in counts.items())


def _lookup(table: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of each (N, 2) int64 ``query`` row in the lexicographically sorted (M, 2) ``table``; −1 if absent
    (the first of equal rows)."""
    if table.shape[0] == 0:
        return np.full(query.shape[0], -1, dtype=np.int64)
    tv = np.ascontiguousarray(table).view([("a", "<i8"), ("b", "<i8")]).ravel()
    qv = np.ascontiguousarray(query).view([("a", "<i8"), ("b", "<i8")]).ravel()
    at = np.minimum(np.searchsorted(tv, qv, side="left"), tv.size - 1)
    return np.where(tv[at] == qv, at, -1).astype(np.int64)
