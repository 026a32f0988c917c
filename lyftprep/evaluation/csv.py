"""l5kit's ground-truth and prediction CSVs (``evaluation/csv_utils.py``), read with polars (multi-threaded, ~40×
l5kit's ``csv.DictReader``) and written in its exact layout.

Ground truth: ``timestamp,track_id,avail_0..avail_{T-1},coord_x00,coord_y00,coord_x01,…`` (availabilities as
``1.0``/``0.0``, offsets with 5 decimals). Predictions: ``timestamp,track_id,conf_0,conf_1,conf_2`` then, per mode
m and step t, ``coord_x{m}{t},coord_y{m}{t}`` (no separator between m and t), always :data:`MAX_MODES` modes (fewer
are padded with zero coordinates and confidence 0; a single-mode (N, T, 2) array is mode 0 with confidence 1).
Offsets are world-frame metres from each agent's centroid at the present frame.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from lyftprep.errors import BadInputError

MAX_MODES = 3
_COORD_FMT = "%.5f"


@dataclass
class GroundTruth:
    """One row per agent to predict: frame timestamp, track id, (N, T, 2) float64 offsets, (N, T) availability."""

    timestamp: np.ndarray
    track_id: np.ndarray
    coords: np.ndarray
    avails: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamp.shape[0])


@dataclass
class Predictions:
    """One row per agent: timestamp, track id, (N, M, T, 2) float64 offsets, (N, M) confidences summing to 1."""

    timestamp: np.ndarray
    track_id: np.ndarray
    coords: np.ndarray
    confs: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamp.shape[0])


def coord_keys(steps: int, mode: int = 0) -> list[str]:
    """``coord_x{mode}{t}, coord_y{mode}{t}`` for t = 0 … steps − 1, interleaved x, y."""
    return [f"coord_{axis}{mode}{t}" for t in range(steps) for axis in ("x", "y")]


def gt_header(steps: int) -> list[str]:
    return ["timestamp", "track_id"] + [f"avail_{t}" for t in range(steps)] + coord_keys(steps)


def pred_header(steps: int) -> list[str]:
    head = ["timestamp", "track_id"] + [f"conf_{m}" for m in range(MAX_MODES)]
    for m in range(MAX_MODES):
        head += coord_keys(steps, m)
    return head


def _write_rows(path: str | os.PathLike[str], header: list[str], keys: np.ndarray, values: np.ndarray, fmts) -> None:
    """Write ``keys`` (N, 2) int64 and ``values`` (N, K) float64 with per-column %-formats ``fmts`` (atomic)."""
    line = "%d,%d," + ",".join(fmts) + "\r\n"  # csv.DictWriter's line ending, as l5kit writes
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        fh.write(",".join(header) + "\r\n")
        for k, v in zip(keys.tolist(), values.tolist()):
            fh.write(line % (k[0], k[1], *v))
    os.replace(tmp, path)


def write_gt_csv(path: str | os.PathLike[str], gt: GroundTruth) -> None:
    """Write ``gt`` as l5kit's ``write_gt_csv`` does."""
    n, steps, _ = gt.coords.shape
    values = np.concatenate([gt.avails.astype(np.float64), gt.coords.reshape(n, steps * 2)], axis=1)
    keys = np.stack([gt.timestamp.astype(np.int64), gt.track_id.astype(np.int64)], axis=1)
    _write_rows(path, gt_header(steps), keys, values, ["%.1f"] * steps + [_COORD_FMT] * (2 * steps))


def as_predictions(
    timestamp: np.ndarray, track_id: np.ndarray, coords: np.ndarray, confs: np.ndarray | None = None
) -> Predictions:
    """Checked :class:`Predictions` padded to :data:`MAX_MODES` modes; (N, T, 2) ``coords`` is one mode of conf 1."""
    coords = np.asarray(coords, dtype=np.float64)
    if coords.ndim == 3:
        if confs is not None:
            raise ValueError("single-mode coords (N, T, 2) take no confidences")
        coords = coords[:, None]
        confs = np.ones((coords.shape[0], 1))
    if coords.ndim != 4 or coords.shape[-1] != 2:
        raise ValueError(f"coords must be (N, T, 2) or (N, M, T, 2), got {coords.shape}")
    n, m, steps, _ = coords.shape
    confs = np.asarray(confs, dtype=np.float64)
    if confs.shape != (n, m):
        raise ValueError(f"confs must be ({n}, {m}), got {confs.shape}")
    if m > MAX_MODES:
        raise ValueError(f"at most {MAX_MODES} modes, got {m}")
    if not np.allclose(confs.sum(axis=1), 1.0):
        bad = int(np.flatnonzero(~np.isclose(confs.sum(axis=1), 1.0))[0])
        raise ValueError(f"confidences of row {bad} sum to {confs[bad].sum()}, not 1")
    timestamp, track_id = np.asarray(timestamp, dtype=np.int64), np.asarray(track_id, dtype=np.int64)
    if timestamp.shape != (n,) or track_id.shape != (n,):
        raise ValueError(f"timestamps and track ids must be ({n},), got {timestamp.shape} and {track_id.shape}")
    padded = np.zeros((n, MAX_MODES, steps, 2))
    padded[:, :m] = coords
    conf_padded = np.zeros((n, MAX_MODES))
    conf_padded[:, :m] = confs
    return Predictions(timestamp, track_id, padded, conf_padded)


def write_pred_csv(
    path: str | os.PathLike[str],
    timestamp: np.ndarray,
    track_id: np.ndarray,
    coords: np.ndarray,
    confs: np.ndarray | None = None,
) -> Predictions:
    """Write predictions as l5kit's ``write_pred_csv`` does (confidences as Python float reprs, as its
    ``csv.DictWriter`` writes float64); returns what was written."""
    pred = as_predictions(timestamp, track_id, coords, confs)
    n, _, steps, _ = pred.coords.shape
    values = np.concatenate([pred.confs, pred.coords.reshape(n, MAX_MODES * steps * 2)], axis=1)
    keys = np.stack([pred.timestamp, pred.track_id], axis=1)
    _write_rows(path, pred_header(steps), keys, values, ["%r"] * MAX_MODES + [_COORD_FMT] * (MAX_MODES * steps * 2))
    return pred


def _read_table(path: str | os.PathLike[str], what: str, header_of, fixed: int, per_step: int):
    """Read a CSV whose header must be ``header_of(T)`` with ``fixed + per_step * T`` columns."""
    where = f"{what} file '{os.fspath(path)}'"
    try:
        with open(path, "rb") as fh:
            first = fh.readline().decode("utf-8", "replace").strip()
    except OSError as exc:
        raise BadInputError(where, f"cannot be read ({exc.strerror or exc})") from None
    names = first.split(",") if first else []
    steps, rest = divmod(len(names) - fixed, per_step)
    if len(names) <= fixed or rest:
        raise BadInputError(where, f"header has {len(names)} columns; expected {fixed} + {per_step} per future step")
    expected = header_of(steps)
    if names != expected:
        k = next(i for i, (a, b) in enumerate(zip(names, expected)) if a != b)
        raise BadInputError(where, f"column {k} is '{names[k]}', expected '{expected[k]}' (l5kit's layout)")
    schema = {name: pl.Float64 for name in names}
    schema.update(timestamp=pl.Int64, track_id=pl.Int64)
    try:
        df = pl.read_csv(path, schema=schema, has_header=True)
    except (pl.exceptions.PolarsError, OSError) as exc:
        raise BadInputError(where, f"unreadable ({str(exc).splitlines()[0]})") from None
    nulls = df.null_count().row(0)
    if any(nulls):
        k = next(i for i, n in enumerate(nulls) if n)
        raise BadInputError(where, f"column '{names[k]}' has empty values")
    return where, steps, (df["timestamp"].to_numpy(), df["track_id"].to_numpy()), df


def _matrix(df: pl.DataFrame, names: list[str]) -> np.ndarray:
    """(rows, len(names)) float64, C-ordered, filled column by column (no second copy of the table)."""
    out = np.empty((df.height, len(names)))
    for k, name in enumerate(names):
        out[:, k] = df[name].to_numpy()
    return out


def read_gt_csv(path: str | os.PathLike[str]) -> GroundTruth:
    """Read an l5kit ground-truth CSV (clear errors on a wrong header, a non-number, an availability not 0/1)."""
    where, steps, (ts, tid), df = _read_table(path, "ground-truth", gt_header, 2, 3)
    avails = _matrix(df, df.columns[2 : 2 + steps])
    if not np.isin(avails, (0.0, 1.0)).all():
        r = int(np.flatnonzero(~np.isin(avails, (0.0, 1.0)).all(axis=1))[0])
        raise BadInputError(where, f"row {r + 1} (track_id {tid[r]}, timestamp {ts[r]}): availability not 0 or 1")
    coords = _matrix(df, df.columns[2 + steps :]).reshape(-1, steps, 2)
    _check_finite(where, coords, ts, tid)
    return GroundTruth(ts, tid, coords, avails)


def read_pred_csv(path: str | os.PathLike[str]) -> Predictions:
    """Read an l5kit prediction CSV; confidences must be finite and sum to 1 per row (l5kit asserts both)."""
    where, steps, (ts, tid), df = _read_table(path, "prediction", pred_header, 2 + MAX_MODES, 2 * MAX_MODES)
    confs = _matrix(df, df.columns[2 : 2 + MAX_MODES])
    coords = _matrix(df, df.columns[2 + MAX_MODES :]).reshape(-1, MAX_MODES, steps, 2)
    del df
    _check_finite(where, coords, ts, tid)
    _check_finite(where, confs, ts, tid)
    bad = ~np.isclose(confs.sum(axis=1), 1.0)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise BadInputError(
            where, f"row {r + 1} (track_id {tid[r]}, timestamp {ts[r]}): confidences sum to {confs[r].sum():.6g}, not 1"
        )
    return Predictions(ts, tid, coords, confs)


def _check_finite(where: str, values: np.ndarray, ts: np.ndarray, tid: np.ndarray) -> None:
    bad = ~np.isfinite(values.reshape(values.shape[0], -1)).all(axis=1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise BadInputError(where, f"row {r + 1} (track_id {tid[r]}, timestamp {ts[r]}): a value is not finite")
