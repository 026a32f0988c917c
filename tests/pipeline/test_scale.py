"""A cache of many shards: readers within 256 descriptors, flat worker memory, packed shards, stores added and
garbage collected, planning that reads no scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from lyftprep.catalog import Catalog
from lyftprep.io import open_store
from lyftprep.pipeline.config import ShardConfig, load_catalog
from lyftprep.pipeline.plan import scenes_per_shard
from lyftprep.pipeline.runner import run_build
from tests.pipeline.conftest import write_catalog, write_small_store

MANY_SHARDS = 300


def build(catalog: Path, **kw):
    return run_build(load_catalog(catalog), workers=kw.pop("workers", 0), progress=False, log=lambda *_: None, **kw)


@pytest.fixture(scope="module")
def many_shards(tmp_path_factory) -> Path:
    """A cache of 300 one-scene shards (three samples each)."""
    root = tmp_path_factory.mktemp("many")
    store = write_small_store(root / "data" / "scenes.zarr", n_scenes=MANY_SHARDS, n_frames=5)
    catalog = write_catalog(root / "catalog.yaml", {"toy": {"store": str(store)}}, ["none"], scenes_per_shard=1)
    report = build(catalog)
    assert report.failures == [] and report.ran["static"] == MANY_SHARDS
    return catalog


def _run_python(code: str, nofile: int | None = None) -> dict:
    """Run ``code`` in a fresh interpreter (optionally under RLIMIT_NOFILE) and return the JSON it prints last."""
    import resource

    def limit() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    res = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env, preexec_fn=limit,
        timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_an_epoch_over_300_shards_under_256_descriptors(many_shards):
    out = _run_python(
        f"""
        import json, os, resource
        import numpy as np
        from lyftprep.catalog import Catalog
        from lyftprep.torch import ShardDataset
        ds = ShardDataset(Catalog.open({str(many_shards)!r}), inputs="hybrid", with_map=False)
        peak = 0
        for i in np.random.default_rng(0).permutation(len(ds)):
            ds[int(i)]
            peak = max(peak, len(os.listdir("/proc/self/fd")))
        shards = len(np.unique(np.asarray(ds.reader._records["shard_index"])))
        print(json.dumps({{"n": len(ds), "peak": peak, "shards": shards,
                          "limit": resource.getrlimit(resource.RLIMIT_NOFILE)[0]}}))
        """,
        nofile=256,
    )
    assert out["limit"] == 256 and out["shards"] == MANY_SHARDS and out["n"] == 3 * MANY_SHARDS
    assert out["peak"] <= 256


@pytest.mark.slow
def test_a_loader_workers_memory_stays_flat_over_an_epoch(many_shards):
    """Two persistent DataLoader workers (fork) read every sample of 300 shards twice. The first epoch warms
    everything up (the allocator's arenas, the readers' bounded caches); the second, an equal round, must not
    grow: the Python and numpy memory that tracemalloc counts (what lyftprep's own state holds, whatever the
    allocator does) by less than 1 MiB, and the RSS (C libraries' buffers too) by less than 8 MiB."""
    out = _run_python(
        f"""
        import json, os, tracemalloc
        import psutil, torch
        from lyftprep.catalog import Catalog
        from lyftprep.torch import ShardDataset, collate

        class Probe(torch.utils.data.Dataset):
            def __init__(self, ds): self.ds = ds
            def __len__(self): return len(self.ds)
            def __getitem__(self, i):
                s = self.ds[i]
                s["rss"] = torch.tensor(psutil.Process().memory_info().rss)
                s["traced"] = torch.tensor(tracemalloc.get_traced_memory()[0])
                s["pid"] = torch.tensor(os.getpid())
                return s

        ds = Probe(ShardDataset(Catalog.open({str(many_shards)!r}), inputs="trackbased", compact=True,
                                with_map=False))
        loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, num_workers=2, collate_fn=collate,
                                             multiprocessing_context="fork", persistent_workers=True,
                                             worker_init_fn=lambda _: tracemalloc.start(),
                                             generator=torch.Generator().manual_seed(0))
        epochs = []
        for _ in range(2):
            seen = {{}}
            for batch in loader:
                for pid, rss, traced in zip(batch["pid"].tolist(), batch["rss"].tolist(), batch["traced"].tolist()):
                    seen.setdefault(str(pid), []).append((rss, traced))
            epochs.append(seen)
        print(json.dumps(epochs))
        """
    )
    first, second = out
    assert len(first) == 2 and first.keys() == second.keys()  # the same two workers in both epochs
    for pid in first:
        (rss1, traced1), (rss2, traced2) = first[pid][-1], second[pid][-1]
        assert traced2 - traced1 < 2**20, (pid, first[pid][len(first[pid]) // 5], first[pid][-1], second[pid][-1])
        assert rss2 - rss1 < 8 * 2**20, (pid, first[pid][len(first[pid]) // 5], first[pid][-1], second[pid][-1])


def test_reader_state_holds_no_python_object_per_sample(many_shards):
    from lyftprep.shards.samples import SampleReader

    reader = SampleReader(Catalog.open(many_shards), with_map=False)
    assert isinstance(reader._records, np.memmap) and reader._records.shape[0] == 3 * MANY_SHARDS
    per_sample = [k for k, v in vars(reader).items() if isinstance(v, list | dict) and len(v) >= len(reader)]
    assert per_sample == []
    clone = __import__("pickle").loads(__import__("pickle").dumps(reader))
    assert isinstance(clone._records, np.memmap)  # re-mapped, not copied
    np.testing.assert_array_equal(clone[17]["history"], reader[17]["history"])


def test_shards_pack_scenes_to_the_sample_target(tmp_path):
    store = write_small_store(tmp_path / "data" / "scenes.zarr", n_scenes=10, n_frames=30)  # 28 samples a scene
    catalog = write_catalog(tmp_path / "catalog.yaml", {"toy": {"store": str(store)}}, ["none"])
    doc = yaml.safe_load(catalog.read_text())
    doc["shards"] = {"samples_per_shard": 100}
    catalog.write_text(yaml.safe_dump(doc))
    build(catalog)
    cat = Catalog.open(catalog)
    shards = cat.source_index().shards
    assert [s["key"] for s in shards] == [
        "scenes.s000000-000003",
        "scenes.s000004-000007",
        "scenes.s000008-000011",
    ]
    assert [s["n_samples"] for s in shards] == [112, 112, 56]
    files = list((tmp_path / "cache" / "sources" / "toy").rglob("*"))
    assert len([f for f in files if f.is_file()]) == 3 * (5 + 5) + 4 + 2  # 3 shards, the index, the noise index
    samples = cat.samples()
    assert samples["sample_id"].to_list() == list(range(280))


def test_block_size_from_targets():
    cfg = ShardConfig(samples_per_shard=2048, max_agent_rows_per_shard=2_000_000)
    assert scenes_per_shard(cfg, np.full(10, 246), np.full(10, 20_802)) == 8
    assert scenes_per_shard(cfg, np.full(10, 5), np.full(10, 20_802)) == 96  # bounded by the agent rows
    assert scenes_per_shard(ShardConfig(scenes_per_shard=3), np.full(10, 5), np.full(10, 9)) == 3
    assert scenes_per_shard(cfg, np.full(10, 100_000), np.full(10, 9)) == 1


def test_adding_a_store_builds_only_its_shards(tmp_path):
    a = write_small_store(tmp_path / "data" / "a.zarr", n_scenes=2, seed=0)
    b = write_small_store(tmp_path / "data" / "b.zarr", n_scenes=2, seed=10)
    catalog = write_catalog(tmp_path / "catalog.yaml", {"toy": {"store": str(a)}}, ["none", "idswitch-p0.5-N"])
    build(catalog)
    before = Catalog.open(catalog).samples()
    shard_files = {p: p.stat().st_mtime_ns for p in (tmp_path / "cache" / "sources").rglob("a.s*")}
    doc = yaml.safe_load(catalog.read_text())
    doc["sources"]["toy"]["store"] = [str(a), str(b)]
    catalog.write_text(yaml.safe_dump(doc))
    report = build(catalog)
    assert report.ran == {"static": 2, "tracks": 4, "identity": 4}, report.ran  # b's two shards, two settings
    assert shard_files and {p: p.stat().st_mtime_ns for p in shard_files} == shard_files  # a's left alone
    cat = Catalog.open(catalog)
    after = cat.samples()
    assert after.height == 2 * before.height
    assert after.head(before.height).drop("shard_index").equals(before.drop("shard_index"))
    assert after["store_index"].to_list() == [0] * before.height + [1] * before.height
    tracks = cat.tracks(noise="idswitch-p0.5-N")
    assert set(tracks["store_index"].unique().to_list()) == {0, 1}
    assert build(catalog).nothing_to_do


def test_gc_removes_what_the_catalog_no_longer_references(small_catalog, capsys):
    from lyftprep.cli import main

    build(small_catalog)
    cache = small_catalog.parent / "cache"
    doc = yaml.safe_load(small_catalog.read_text())
    doc["noise"]["settings"] = ["none", {"name": "idswitch-p0.5-N", "seed": 9}]  # reseed one, drop another
    small_catalog.write_text(yaml.safe_dump(doc))
    build(small_catalog)
    (cache / "sources" / "toy" / "static" / ".tmp-0123456789-orphan").write_bytes(b"x")  # a killed write
    assert main(["gc", "--catalog", str(small_catalog), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "would remove" in out and "noise outputs" in out
    dropped = cache / "sources" / "toy" / "noise" / "idswitch-p0.5-1"
    assert dropped.is_dir()  # a dry run removes nothing
    assert main(["gc", "--catalog", str(small_catalog)]) == 0
    assert "removed" in capsys.readouterr().out
    assert not dropped.exists() and not (cache / "sources" / "toy" / "noise_index" / "idswitch-p0.5-1").exists()
    assert not list((cache / "sources" / "toy" / "static").glob(".tmp-*"))
    assert build(small_catalog).nothing_to_do  # nothing the catalog needs was removed
    from lyftprep.pipeline.verify import verify_catalog

    assert verify_catalog(Catalog.open(small_catalog)).faults == []
    assert main(["gc", "--catalog", str(small_catalog), "--dry-run"]) == 0
    assert "would remove 0 file(s)" in capsys.readouterr().out


def test_gc_refuses_while_a_build_holds_the_lock(small_catalog, capsys):
    from lyftprep.cache.lock import cache_lock
    from lyftprep.cli import main

    build(small_catalog)
    cache = str(small_catalog.parent / "cache")
    code = "import sys; from lyftprep.cache.lock import cache_lock\nwith cache_lock(sys.argv[1]):\n"
    code += "    print('held', flush=True); sys.stdin.read()"  # held until the test closes its stdin
    holder = subprocess.Popen([sys.executable, "-c", code, cache], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["gc", "--catalog", str(small_catalog)]) == 1
        assert "locked by pid" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    with cache_lock(cache):
        pass  # free again


def test_scene_row_ranges_equal_reading_each_scene(tmp_path):
    store = open_store(write_small_store(tmp_path / "s.zarr", n_scenes=7, n_frames=12))
    ranges = store.scene_row_ranges()
    for s in range(store.n_scenes):
        scene = store.read_scene(s)
        assert tuple(ranges["agents"][s]) == (scene.agent_row0, scene.agent_row0 + scene.n_agents)
        assert tuple(ranges["frames"][s]) == (scene.frame0, scene.frame0 + scene.n_frames)


def test_a_repeated_store_is_a_valid_store_of_distinct_scenes(real_zarr, tmp_path):
    from lyftprep.synth.repeat import repeat_store

    path = repeat_store(real_zarr, tmp_path / "rep.zarr", 5, frames=20)
    store = open_store(path)
    assert store.n_scenes == 5 and store.n_frames == 100
    scenes = [store.read_scene(s) for s in range(5)]  # validated: intervals, times moving forward, values
    original = open_store(real_zarr).read_scene(0)
    for k, scene in enumerate(scenes):
        np.testing.assert_array_equal(scene.centroid_m, original.centroid_m[: scene.n_agents])
        assert scene.timestamp_ns[0] > (scenes[k - 1].timestamp_ns[-1] if k else 0)
