"""Integer index arrays stored as first differences in a narrow dtype (the static group's boxes and history).

Why: a sample's pool indices ascend (the pool is step-major and each step's rows are in storage order), so along
the box axis and along the history steps their differences are small and repeat, which zstd packs into a third
of the bytes of the int32 values (boxes 0.9 → 0.3 kB, history indices 0.4 → 0.15 kB a sample on the real
scene). The differences are modular in the stored dtype, so a running sum in that dtype gives every value back
exactly whenever the values themselves fit it (the writer picks int16 while the shard's pool, slots and steps
do, else int32); no value range is assumed of the differences.
"""

from __future__ import annotations

import numpy as np


def narrowed(values: np.ndarray, dtype: np.dtype | type) -> np.ndarray:
    """Integer ``values`` as ``dtype``; raises when one does not fit (a cast would change it)."""
    values = np.asarray(values)
    _check_fits(values, np.dtype(dtype))
    return values.astype(dtype)


def to_deltas(values: np.ndarray, axis: int, dtype: np.dtype | type) -> np.ndarray:
    """First differences of integer ``values`` along ``axis`` (the first entry kept as is), wrapped into
    ``dtype``; raises when a value does not fit ``dtype`` (it would not come back)."""
    values = np.asarray(values, dtype=np.int64)
    _check_fits(values, np.dtype(dtype))
    return np.diff(values, axis=axis, prepend=0).astype(dtype)


def _check_fits(values: np.ndarray, dtype: np.dtype) -> None:
    info = np.iinfo(dtype)
    if values.size and (int(values.min()) < info.min or int(values.max()) > info.max):
        raise ValueError(f"index values in [{values.min()}, {values.max()}] do not fit {dtype}")


def from_deltas(deltas: np.ndarray, axis: int, dtype: np.dtype | type = np.int32) -> np.ndarray:
    """The values :func:`to_deltas` stored, as a new ``dtype`` array (a running sum in the stored dtype)."""
    return np.cumsum(deltas, axis=axis, dtype=deltas.dtype).astype(dtype)
