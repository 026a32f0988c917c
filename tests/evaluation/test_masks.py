"""mask.npz reading and the frames a mask selects (pure; no store needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lyftprep.errors import BadInputError
from lyftprep.evaluation.masks import masked_frames, read_mask


def test_read_mask_checks_layout_and_length(tmp_path: Path):
    np.savez(tmp_path / "ok.npz", np.array([True, False, True]))
    assert read_mask(tmp_path / "ok.npz", 3, "s.zarr").tolist() == [True, False, True]
    with pytest.raises(BadInputError, match=r"mask file .*ok.npz'.*has 3 values, store 's.zarr' has 4 agent rows"):
        read_mask(tmp_path / "ok.npz", 4, "s.zarr")
    np.savez(tmp_path / "named.npz", mask=np.array([True]))
    with pytest.raises(BadInputError, match=r"has no 'arr_0'.*\['mask'\]"):
        read_mask(tmp_path / "named.npz")
    np.savez(tmp_path / "ints.npz", np.array([1, 0]))
    with pytest.raises(BadInputError, match=r"1-d bool array, is int64"):
        read_mask(tmp_path / "ints.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(BadInputError, match=r"junk.npz'.*cannot be read"):
        read_mask(tmp_path / "junk.npz")
    with pytest.raises(BadInputError, match=r"missing.npz'.*cannot be read"):
        read_mask(tmp_path / "missing.npz")


def test_masked_frames_per_scene():
    # 2 scenes: frames 0-2 and 3-4; agents per frame 2, 0, 3 | 1, 2 → rows 0-1, -, 2-4 | 5, 6-7
    counts = np.array([2, 0, 3, 1, 2])
    ends = np.cumsum(counts)
    intervals = np.stack([ends - counts, ends], axis=1)
    scenes = np.array([[0, 3], [3, 5]])
    mask = np.zeros(8, dtype=bool)
    mask[[3, 4, 7]] = True  # frame 2 of scene 0 (twice), frame 1 of scene 1
    got = masked_frames(mask, intervals, scenes)
    assert [g.tolist() for g in got] == [[2], [1]]
    mask[:] = False
    mask[0] = True
    assert [g.tolist() for g in masked_frames(mask, intervals, scenes)] == [[0], []]
    assert [g.tolist() for g in masked_frames(np.zeros(8, dtype=bool), intervals, scenes)] == [[], []]
