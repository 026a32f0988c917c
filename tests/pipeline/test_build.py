"""``lyftprep build``: builds, resumes, rebuilds exactly what changed, and serves what it built."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import yaml

from lyftprep.catalog import Catalog
from lyftprep.errors import CacheError, CatalogError
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog


def cache_digest(cache: Path) -> dict[str, str]:
    """sha256 of every file under the cache's sources (shards and indices), by relative path."""
    out = {}
    root = cache / "sources"
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def build(catalog: Path, **kw):
    return run_build(load_catalog(catalog), workers=kw.pop("workers", 0), progress=False, log=lambda *_: None, **kw)


def test_build_then_nothing_to_do(small_catalog):
    r1 = build(small_catalog)
    assert r1.failures == []
    assert r1.ran["static"] == 3 and r1.ran["tracks"] == 9 and r1.ran["identity"] == 9
    r2 = build(small_catalog)
    assert r2.nothing_to_do and sum(r2.ran.values()) == 0
    cat = Catalog.open(small_catalog)
    report = verify_catalog(cat)
    assert report.faults == [] and report.not_built == [] and report.checked > 10
    samples = cat.samples(noise="none")
    assert samples.height == 3 * 28  # frames 1..28 of 30
    assert samples["sample_id"].to_list() == list(range(samples.height))
    agents = cat.agents(noise="idswitch-p0.5-N")
    assert agents["history_switched"].any() and agents.height == cat.agents().height
    assert set(cat.tracks(noise="idswitch-p0.5-N").columns) >= {
        "scene_index",
        "frame_index",
        "agent_row",
        "track_id_true",
        "track_id",
    }


def test_changing_one_settings_seed_rebuilds_only_that_setting(small_catalog):
    build(small_catalog)
    cache = Path(small_catalog).parent / "cache"
    before = cache_digest(cache)
    doc = yaml.safe_load(small_catalog.read_text())
    doc["noise"]["settings"][1] = {"name": "idswitch-p0.5-N", "seed": 7}
    small_catalog.write_text(yaml.safe_dump(doc))
    r = build(small_catalog)
    assert r.ran == {"tracks": 3, "identity": 3}, r.ran  # one setting × three shards, nothing else
    after = cache_digest(cache)
    changed = {k.split("/")[0] + "/" + k.split("/")[1] for k in after if before.get(k) != after[k]}
    assert changed <= {"toy/noise", "toy/noise_index"}, changed  # static shards and the index untouched
    assert all("idswitch-p0.5-N" in k for k in after if before.get(k) != after[k])
    gone = set(before) - set(after)  # the old outputs of that setting, removed when the new ones were published
    assert gone and all("idswitch-p0.5-N" in k for k in gone), gone
    assert build(small_catalog).nothing_to_do


def test_changing_a_feature_parameter_never_reuses_a_stale_shard(small_catalog):
    build(small_catalog)
    doc = yaml.safe_load(small_catalog.read_text())
    doc["features"]["future_steps"] = 8
    small_catalog.write_text(yaml.safe_dump(doc))
    with pytest.raises(CacheError, match="stale"):
        Catalog.open(small_catalog).samples()
    r = build(small_catalog)
    assert r.ran["static"] == 3 and r.ran["identity"] == 9 and r.ran["tracks"] == 0
    cat = Catalog.open(small_catalog)
    from lyftprep.shards.samples import SampleReader

    assert SampleReader(cat, with_map=False)[0]["targets"].shape[1] == 8


def test_builds_are_deterministic(small_catalog, tmp_path):
    build(small_catalog)
    first = cache_digest(Path(small_catalog).parent / "cache")
    r = run_build(
        load_catalog(small_catalog, cache=str(tmp_path / "other")), workers=0, progress=False, log=lambda *_: None
    )
    assert r.failures == []
    second = cache_digest(tmp_path / "other")
    assert first == second


def test_noise_subset_builds_only_those_settings(small_catalog):
    r = build(small_catalog, noise=["idswitch-p0.5-1"])
    assert r.ran == {"static": 3, "tracks": 3, "identity": 3}
    cat = Catalog.open(small_catalog)
    assert cat.agents(noise="idswitch-p0.5-1").height > 0
    with pytest.raises(CacheError, match="not built yet"):
        cat.agents(noise="idswitch-p0.5-N")
    with pytest.raises(CatalogError, match="unknown noise setting"):
        build(small_catalog, noise=["idswitch-p0.3-N"])


def test_query_subsets_and_errors(small_catalog):
    build(small_catalog)
    cat = Catalog.open(small_catalog)
    agents = cat.agents()
    fast = cat.query("speed_mps > 3")
    assert fast.height == agents.filter(pl.col("speed_mps") > 3).height > 0
    dense = cat.query("speed_mps > 3 and nn_dist_m < 4", noise="idswitch-p0.5-N")
    assert (dense["nn_dist_m"] < 4).all() and (dense["noise"] == "idswitch-p0.5-N").all()
    with pytest.raises(CatalogError, match="unknown column 'speeed'"):
        cat.query("speeed > 3")
    with pytest.raises(CatalogError, match="unknown noise setting"):
        cat.query("speed_mps > 3", noise="idswitch-p0.9-N")
    with pytest.raises(CatalogError, match="unknown source"):
        cat.agents(source="nope")


def test_history_switches_change_only_identity_dependent_tensors(small_catalog):
    """A switched identity moves displacement vectors, history and states, never the identity-free tensors."""
    from lyftprep.shards.samples import SampleReader

    build(small_catalog)
    cat = Catalog.open(small_catalog)
    switched = cat.agents(noise="idswitch-p0.5-N").filter(pl.col("history_switched"))
    sid = int(switched["sample_id"][0])
    pick = np.array([sid])
    kinds = {}
    for noise in ("none", "idswitch-p0.5-N"):
        for inputs in ("trackfree", "trackbased", "hybrid"):
            kinds[noise, inputs] = SampleReader(cat, noise=noise, inputs=inputs, with_map=False, sample_ids=pick)[0]
    a, b = kinds["none", "trackfree"], kinds["idswitch-p0.5-N", "trackfree"]
    np.testing.assert_array_equal(a["image"], b["image"])  # map + occupancy: identity-free
    np.testing.assert_array_equal(a["targets"], b["targets"])
    np.testing.assert_array_equal(a["targets_avail"], b["targets_avail"])
    assert not np.array_equal(a["history"], b["history"]) or not np.array_equal(a["history_avail"], b["history_avail"])
    da, db = kinds["none", "trackbased"]["image"], kinds["idswitch-p0.5-N", "trackbased"]["image"]
    np.testing.assert_array_equal(da[:4], db[:4])  # map and present occupancy
    assert not np.array_equal(da[4:], db[4:])  # displacement channels moved
    sa, sb = kinds["none", "hybrid"], kinds["idswitch-p0.5-N", "hybrid"]
    np.testing.assert_array_equal(sa["image"], sb["image"])
    assert not np.array_equal(sa["states"], sb["states"])


def test_cache_roots(small_catalog, tmp_path):
    assert load_catalog(small_catalog, cache=f"file://{tmp_path}/c").cache == f"{tmp_path}/c"
    assert load_catalog(small_catalog, cache="s3://bucket/cache").cache == "s3://bucket/cache"  # issue 13
    with pytest.raises(CatalogError, match=r"key 'cache'.*no fsspec filesystem for 'nosuch'"):
        load_catalog(small_catalog, cache="nosuch://bucket/cache")


def test_a_setting_built_for_other_samples_is_refused(small_catalog):
    """Rebuilding the samples for `none` only leaves the other settings' indices pointing at the old samples:
    readers refuse them (stale) instead of pairing their rows with the new samples."""
    build(small_catalog)
    doc = yaml.safe_load(small_catalog.read_text())
    doc["features"]["frame_stride"] = 2
    small_catalog.write_text(yaml.safe_dump(doc))
    build(small_catalog, noise=["none"])
    cat = Catalog.open(small_catalog)
    assert cat.agents(noise="none").height > 0
    with pytest.raises(CacheError, match="another version of the source's samples"):
        cat.agents(noise="idswitch-p0.5-N")
    from lyftprep.shards.samples import SampleReader

    with pytest.raises(CacheError, match="another version"):
        SampleReader(cat, noise="idswitch-p0.5-N", with_map=False)
    build(small_catalog, noise=["idswitch-p0.5-N"])
    assert Catalog.open(small_catalog).agents(noise="idswitch-p0.5-N").height == cat.agents(noise="none").height
