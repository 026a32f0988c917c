"""Label rasters stored and shipped as their non-empty 16 × 16 blocks.

A sample's (P, H, W) label stack is ~1 % non-zero pixels, clustered in boxes: on the real scene ~600 of the
11,264 blocks of a 11 × 512² stack hold any, ~150 kB of its 2.9 MB. Decoding the dense stack is bound by
writing those 2.9 MB (~0.35 ms of zstd a sample, a quarter of a compact sample's load); decoding the blocks
costs ~0.2 ms with the reads (BENCHMARKS.md, loader breakdown). So shards keep the blocks and their numbers
(stored as bit rows, :mod:`lyftprep.features.label_bits`),
the dense forms are composed from them (a memset and one scatter: about what the dense decode cost, still
2.9 MB written), and the compact form ships them to the model's device, where
:func:`lyftprep.torch.models.compose_labels` scatters them: the loader's core never writes the dense stack.

Which blocks: every block a box's pixel bounds touch (from the fixed-point corners the rasteriser draws, with
a pixel of margin), gathered from the drawn stack and kept where any pixel is non-zero: no scan of the dense
stack (~0.3-0.5 ms), the same blocks an exact scan finds (tests/features/test_label_blocks.py).

A block's number is ``step × Hb × Wb + block row × Wb + block col`` (``Hb, Wb = ceil(H / 16), ceil(W / 16)``);
a raster whose sides are not multiples of 16 has its last blocks cut at the edge (their outside pixels are 0).
"""

from __future__ import annotations

import numpy as np

BLOCK_PX = 16


def block_grid(h: int, w: int) -> tuple[int, int]:
    """(Hb, Wb): blocks down and across an H × W raster."""
    return -(-int(h) // BLOCK_PX), -(-int(w) // BLOCK_PX)


def _padded(labels: np.ndarray) -> np.ndarray:
    """The stack with its sides rounded up to whole blocks (a copy only when they are not)."""
    p, h, w = labels.shape
    hb, wb = block_grid(h, w)
    if (h, w) == (hb * BLOCK_PX, wb * BLOCK_PX) and labels.flags.c_contiguous:
        return labels
    out = np.zeros((p, hb * BLOCK_PX, wb * BLOCK_PX), dtype=labels.dtype)
    out[:, :h, :w] = labels
    return out


def _block_rows(stack: np.ndarray) -> np.ndarray:
    """A block-aligned, C-contiguous (P, Hp, Wp) stack as (P · Hb, 16, Wb) items of one block row each (16
    pixels as one opaque item): gathering or scattering blocks moves 16 such items a block instead of 256
    pixels (~5× faster for ~600 blocks than indexing the pixels)."""
    p, hp, _ = stack.shape
    return stack.view(np.dtype(f"V{BLOCK_PX * stack.dtype.itemsize}")).reshape(p * (hp // BLOCK_PX), BLOCK_PX, -1)


def candidate_blocks(fixed: np.ndarray, step: np.ndarray, shift: int, shape: tuple[int, int, int]) -> np.ndarray:
    """Sorted block numbers that boxes may have drawn on: ``fixed`` (B, 4, 2) int corners in 1/2^shift pixels
    (column, row), ``step`` (B,) their history steps, ``shape`` (P, H, W). A superset of the non-empty blocks:
    a filled polygon's pixels lie within its corners' rounded bounds, and a pixel more is added on each side."""
    p, h, w = shape
    hb, wb = block_grid(h, w)
    if len(fixed) == 0:
        return np.zeros(0, dtype=np.int64)
    fixed = np.asarray(fixed, dtype=np.int64)
    lo, hi = (fixed.min(axis=1) >> shift) - 1, (fixed.max(axis=1) >> shift) + 1  # (B, 2) pixel (col, row)
    inside = (hi[:, 0] >= 0) & (lo[:, 0] < w) & (hi[:, 1] >= 0) & (lo[:, 1] < h)
    lo = np.maximum(lo[inside], 0)
    hi = np.minimum(hi[inside], [w - 1, h - 1])
    step = np.asarray(step, dtype=np.int64)[inside]
    c0, r0 = lo[:, 0] // BLOCK_PX, lo[:, 1] // BLOCK_PX
    nc, nr = hi[:, 0] // BLOCK_PX - c0 + 1, hi[:, 1] // BLOCK_PX - r0 + 1
    count = nc * nr
    box = np.repeat(np.arange(count.size), count)  # each (box, block) pair, enumerated
    k = np.arange(box.size) - np.repeat(np.cumsum(count) - count, count)
    rows = r0[box] + k // nc[box]
    cols = c0[box] + k % nc[box]
    marked = np.zeros(p * hb * wb, dtype=bool)
    marked[(step[box] * hb + rows) * wb + cols] = True
    return np.flatnonzero(marked)


def nonempty_blocks(labels: np.ndarray) -> np.ndarray:
    """Sorted numbers of the blocks holding any non-zero pixel, by scanning the whole stack (the reference)."""
    padded = _padded(labels)
    p, hp, wp = padded.shape
    per_block = padded.reshape(p, hp // BLOCK_PX, BLOCK_PX, wp // BLOCK_PX, BLOCK_PX).any(axis=(2, 4))
    return np.flatnonzero(per_block)


def to_blocks(labels: np.ndarray, candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(numbers (n,) int32 ascending, blocks (n, 16, 16) of the labels' dtype): the stack's non-empty blocks,
    looked for among ``candidates`` (see :func:`candidate_blocks`; default: every block)."""
    padded = _padded(labels)
    p, hp, wp = padded.shape
    wb = wp // BLOCK_PX
    numbers = np.arange(p * (hp // BLOCK_PX) * wb) if candidates is None else np.asarray(candidates, np.int64)
    row, col = np.divmod(numbers, wb)
    blocks = _block_rows(padded)[row, :, col].view(padded.dtype).reshape(len(numbers), BLOCK_PX, BLOCK_PX)
    keep = blocks.reshape(len(numbers), BLOCK_PX * BLOCK_PX).any(axis=1)
    return numbers[keep].astype(np.int32), np.ascontiguousarray(blocks[keep])


def clear_blocks(labels: np.ndarray, numbers: np.ndarray) -> np.ndarray:
    """Zero blocks ``numbers`` of ``labels`` in place: a canvas whose drawn pixels all lie in those blocks (its
    :func:`to_blocks` numbers) is all zero again after ~0.02 ms, against ~0.1 ms to zero 11 × 512² (a stack
    whose sides are not whole blocks is zeroed whole)."""
    _, h, w = labels.shape
    hb, wb = block_grid(h, w)
    if (h, w) != (hb * BLOCK_PX, wb * BLOCK_PX) or not labels.flags.c_contiguous:
        labels[...] = 0
        return labels
    row, col = np.divmod(np.asarray(numbers, dtype=np.int64), wb)
    rows = _block_rows(labels)
    rows[row, :, col] = np.zeros(1, dtype=rows.dtype)
    return labels


def from_blocks(
    numbers: np.ndarray, blocks: np.ndarray, shape: tuple[int, int, int], out: np.ndarray | None = None
) -> np.ndarray:
    """The dense (P, H, W) stack of ``blocks`` at block ``numbers`` (zero elsewhere), into ``out`` if given."""
    p, h, w = shape
    hb, wb = block_grid(h, w)
    dtype = blocks.dtype
    if out is None:
        out = np.empty(shape, dtype=dtype)
    whole = (h, w) == (hb * BLOCK_PX, wb * BLOCK_PX) and out.flags.c_contiguous and out.dtype == dtype
    canvas = out if whole else np.empty((p, hb * BLOCK_PX, wb * BLOCK_PX), dtype=dtype)
    canvas.fill(0)
    row, col = np.divmod(np.asarray(numbers, dtype=np.int64), wb)
    items = np.ascontiguousarray(blocks, dtype=dtype).view(_block_rows(canvas).dtype).reshape(-1, BLOCK_PX)
    _block_rows(canvas)[row, :, col] = items
    if not whole:
        out[...] = canvas[:, :h, :w]
    return out
