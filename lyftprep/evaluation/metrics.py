"""l5kit's multi-modal metrics (``evaluation/metrics.py``), vectorised over all agents at once.

Per agent, with ground truth g (T, 2), availability a (T,), predictions p (M, T, 2) and confidences c (M,), the
squared error of mode m at step t is e[m, t] = Σ_xy (a_t · (g_t − p[m, t]))². Then, as l5kit computes them:

- ``neg_multi_log_likelihood`` = −log Σ_m exp(log c_m − ½ Σ_t e[m, t]) (log-sum-exp with the max subtracted);
- ``rmse`` = √(2 · nll / T);
- ``prob_true_mode`` (M,) = softmax_m(log c_m − ½ Σ_t e[m, t]);
- ``time_displace`` (T,) = Σ_m prob_true_mode_m · √e[m, t];
- ``average_displacement_error_oracle/_mean`` = min/mean over modes of mean_t √e[m, t];
- ``final_displacement_error_oracle/_mean`` = min/mean over modes of √e[m, T − 1].

Availability zeroes a missing step's error but the means still divide by T, FDE takes step T − 1 whatever its
availability, and the "mean" variants average over all the CSV's modes (padded zero modes included): that is
l5kit's protocol, not lyftprep's (pipelines/PROTOCOL.md). Each metric is then averaged over agents, as
``compute_metrics_csv`` does, after joining ground truth and predictions on (track_id, timestamp).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from lyftprep.errors import BadInputError
from lyftprep.evaluation.csv import MAX_MODES, GroundTruth, Predictions, as_predictions, read_gt_csv, read_pred_csv

METRICS = (
    "neg_multi_log_likelihood",
    "time_displace",
    "average_displacement_error_oracle",
    "average_displacement_error_mean",
    "final_displacement_error_oracle",
    "final_displacement_error_mean",
    "prob_true_mode",
    "rmse",
)
BLOCK_AGENTS = 8192  # agents per block: bounds the (block, M, T) temporaries whatever the set's size


def agent_metrics(gt: np.ndarray, pred: np.ndarray, confs: np.ndarray, avails: np.ndarray) -> dict[str, np.ndarray]:
    """Every metric per agent: gt (N, T, 2), pred (N, M, T, 2), confs (N, M), avails (N, T) → arrays (N, …)."""
    gt, pred = np.asarray(gt, dtype=np.float64), np.asarray(pred, dtype=np.float64)
    confs, avails = np.asarray(confs, dtype=np.float64), np.asarray(avails, dtype=np.float64)
    n, m, steps, _ = pred.shape
    if gt.shape != (n, steps, 2) or confs.shape != (n, m) or avails.shape != (n, steps):
        raise ValueError(
            f"shapes: gt {gt.shape}, pred {pred.shape}, confs {confs.shape}, avails {avails.shape} "
            "(expected (N, T, 2), (N, M, T, 2), (N, M), (N, T))"
        )
    diff = (gt[:, None] - pred) * avails[:, None, :, None]
    err2 = np.einsum("nmtc,nmtc->nmt", diff, diff)  # (N, M, T)
    with np.errstate(divide="ignore"):  # a mode of confidence 0 has log −inf: it then weighs nothing
        logit = np.log(confs) - 0.5 * err2.sum(axis=2)
    top = logit.max(axis=1, keepdims=True)
    weights = np.exp(logit - top)
    total = weights.sum(axis=1)
    nll = -np.log(total) - top[:, 0]
    prob = weights / total[:, None]
    dist = np.sqrt(err2)
    ade = dist.mean(axis=2)
    fde = dist[:, :, -1]
    return {
        "neg_multi_log_likelihood": nll,
        "time_displace": np.einsum("nm,nmt->nt", prob, dist),
        "average_displacement_error_oracle": ade.min(axis=1),
        "average_displacement_error_mean": ade.mean(axis=1),
        "final_displacement_error_oracle": fde.min(axis=1),
        "final_displacement_error_mean": fde.mean(axis=1),
        "prob_true_mode": prob,
        "rmse": np.sqrt(2.0 * nll / steps),
    }


def _blocks(n: int) -> Iterator[slice]:
    for start in range(0, n, BLOCK_AGENTS):
        yield slice(start, min(start + BLOCK_AGENTS, n))


def lyft_metrics(
    gt: np.ndarray,
    pred: np.ndarray,
    confs: np.ndarray | None,
    avails: np.ndarray,
    max_modes: int | None = MAX_MODES,
) -> dict[str, float | np.ndarray]:
    """Mean over agents of every metric, for in-memory arrays (pred (N, T, 2) single-mode or (N, M, T, 2)).

    With ``max_modes`` (default 3, the CSV's) predictions are padded to that many modes first, exactly as writing
    them with ``write_pred_csv`` and scoring the file would; ``None`` scores the modes as given.
    """
    pred = np.asarray(pred, dtype=np.float64)
    n = pred.shape[0]
    if max_modes is not None:
        p = as_predictions(np.zeros(n, dtype=np.int64), np.arange(n), pred, confs)
        pred, confs = p.coords, p.confs
    elif pred.ndim == 3:
        pred, confs = pred[:, None], np.ones((n, 1))
    if n == 0:
        raise ValueError("no agents to score")
    return _means(gt, pred, confs, avails, np.arange(n))


def _means(gt, pred, confs, avails, rows: np.ndarray) -> dict[str, float | np.ndarray]:
    """Mean over agents of every metric; agent i's predictions are ``pred[rows[i]]`` (gathered block by block, so
    a reordered copy of all predictions is never made)."""
    n = gt.shape[0]
    sums: dict[str, np.ndarray] = {}
    for b in _blocks(n):
        r = rows[b]
        per_agent = agent_metrics(gt[b], pred[r], confs[r], avails[b])
        for name, values in per_agent.items():
            s = values.sum(axis=0)
            sums[name] = s if name not in sums else sums[name] + s
    return {name: (float(sums[name]) / n if sums[name].ndim == 0 else sums[name] / n) for name in METRICS}


def join(gt: GroundTruth, pred: Predictions, gt_where: str = "ground truth", pred_where: str = "predictions"):
    """Row of ``pred`` for each row of ``gt``, joined on (track_id, timestamp) as ``compute_metrics_csv`` does;
    a missing, unknown or repeated agent is an error naming it (l5kit prints them and raises ValueError)."""
    gk, pk, name = _codes(gt, pred)
    for keys, where in ((gk, gt_where), (pk, pred_where)):
        uniq, counts = np.unique(keys, return_counts=True)
        if (counts > 1).any():
            raise BadInputError(where, f"agent ({name(uniq[counts > 1][0])}) appears {counts.max()} times")
    rows = _find(pk, gk)
    missing = np.flatnonzero(rows < 0)
    unknown = pk[_find(gk, pk) < 0]
    if missing.size or unknown.size:
        parts = []
        if missing.size:
            first = name(gk[missing[0]])
            parts.append(f"{missing.size} agent(s) of the ground truth have no prediction (first: {first})")
        if unknown.size:
            parts.append(f"{unknown.size} predicted agent(s) are not in the ground truth (first: {name(unknown[0])})")
        raise BadInputError(pred_where, "; ".join(parts) + f" ({len(gt)} agents expected, {len(pred)} predicted)")
    return rows


def _find(table: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index in ``table`` of each key of ``query``; −1 where it is absent."""
    if table.size == 0:
        return np.full(query.size, -1, dtype=np.int64)
    order = np.argsort(table, kind="stable")
    at = np.minimum(np.searchsorted(table[order], query), table.size - 1)
    return np.where(table[order][at] == query, order[at], -1).astype(np.int64)


def _codes(gt: GroundTruth, pred: Predictions):
    """One int64 code per (track_id, timestamp) of both tables (ranks of each part, combined: one sort of int64s
    instead of structured keys), and a function naming a code's agent."""
    tids, tid_rank = np.unique(np.concatenate([gt.track_id, pred.track_id]), return_inverse=True)
    stamps, ts_rank = np.unique(np.concatenate([gt.timestamp, pred.timestamp]), return_inverse=True)
    codes = ts_rank.astype(np.int64) * max(tids.size, 1) + tid_rank
    n = len(gt)

    def name(code: int) -> str:
        return f"track_id {tids[int(code) % tids.size]}, timestamp {stamps[int(code) // tids.size]}"

    return codes[:n], codes[n:], name


def score(gt: GroundTruth, pred: Predictions, **where: str) -> dict[str, float | np.ndarray]:
    """l5kit's metrics of ``pred`` against ``gt`` (joined on (track_id, timestamp); steps must agree)."""
    if pred.coords.shape[2] != gt.coords.shape[1]:
        raise BadInputError(
            where.get("pred_where", "predictions"),
            f"{pred.coords.shape[2]} future steps, the ground truth has {gt.coords.shape[1]}",
        )
    rows = join(gt, pred, **where)
    if len(gt) == 0:
        raise BadInputError(where.get("gt_where", "ground truth"), "has no agents to score")
    return _means(gt.coords, pred.coords, pred.confs, gt.avails, rows)


def score_csv(gt_path: str | os.PathLike[str], pred_path: str | os.PathLike[str]) -> dict[str, float | np.ndarray]:
    """``compute_metrics_csv(gt_path, pred_path, <all metrics>)`` without l5kit."""
    return score(
        read_gt_csv(gt_path),
        read_pred_csv(pred_path),
        gt_where=f"ground-truth file '{os.fspath(gt_path)}'",
        pred_where=f"prediction file '{os.fspath(pred_path)}'",
    )
