"""A noise setting's group stores only where its indices differ from the dataset identities' (issue 24), and
readers refuse a cache whose shards hold another layout, naming the command that rebuilds."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.errors import CacheError
from lyftprep.features.compose import apply_identity_diff, identity_diff


def test_a_diff_applied_to_the_truth_gives_the_setting_back():
    rng = np.random.default_rng(0)
    truth = rng.integers(-1, 50, size=(7, 11)).astype(np.int32)
    setting = truth.copy()
    setting[2, 3:] = -1
    setting[5, 0] = 49
    d = identity_diff(setting, truth)
    assert d.dtype == np.int32 and d.shape == (int((setting != truth).sum()), 2)
    assert (np.diff(d[:, 0]) > 0).all() and d[:, 0].min() >= 1
    padded = np.concatenate([d, np.zeros((4, 2), np.int32)])  # the shard's padding: (0, 0) rows
    np.testing.assert_array_equal(apply_identity_diff(truth.copy(), padded), setting)
    assert identity_diff(truth, truth).shape == (0, 2)
    np.testing.assert_array_equal(apply_identity_diff(truth.copy(), np.zeros((3, 2), np.int32)), truth)
    links = np.array([3, -1, 5, -2], np.int32)
    moved = links.copy()
    moved[1] = 4
    both = np.concatenate([d, identity_diff(moved, links) * np.array([-1, 1], np.int32), np.zeros((2, 2), np.int32)])
    np.testing.assert_array_equal(apply_identity_diff(truth.copy(), both), setting)  # box entries ignored
    np.testing.assert_array_equal(apply_identity_diff(links.copy(), both, boxes=True), moved)


def test_readers_refuse_a_cache_of_another_layout_with_the_rebuild_command(tmp_path, monkeypatch):
    from lyftprep import catalog as catalog_module
    from lyftprep.catalog import Catalog
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build
    from tests.pipeline.conftest import write_catalog, write_small_store

    store = write_small_store(tmp_path / "data" / "scenes.zarr", n_scenes=1)
    path = write_catalog(tmp_path / "catalog.yaml", {"toy": {"store": str(store), "split": "train"}}, ["none"])
    assert run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None).failures == []
    assert len(Catalog.open(path).source_index("toy").info["shards"]) >= 1
    monkeypatch.setattr(catalog_module, "GROUP_VERSIONS", {"static": 99, "identity": 99})
    with pytest.raises(CacheError, match=r"another shard layout.*run `lyftprep build --catalog"):
        Catalog.open(path).source_index("toy")


def test_the_shard_wide_diff_splits_into_each_samples_own():
    from lyftprep.shards.features import _split_diff

    rng = np.random.default_rng(1)
    p, counts = 3, [2, 0, 3, 1]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    truth = rng.integers(-1, 9, (offsets[-1], p)).astype(np.int32)
    setting = truth.copy()
    setting[rng.random(setting.shape) < 0.4] = 7
    parts = _split_diff(setting, truth, offsets * p)
    assert len(parts) == len(counts)
    for i, part in enumerate(parts):
        a, b = offsets[i], offsets[i + 1]
        np.testing.assert_array_equal(part, identity_diff(setting[a:b], truth[a:b]))
