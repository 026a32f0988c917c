"""Planning a store on an object store (moto's S3 server on loopback, tests/cache/s3.py) costs one listing per
array, whatever its number of chunks: chunk sizes come with the listing, never one request per chunk."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from lyftprep.io import open_store, write_store, writer
from lyftprep.io.writer import scenes_to_arrays
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.inputs import SourceInputs
from lyftprep.pipeline.plan import plan_source_shards
from tests.cache.s3 import S3, moto_server, new_bucket, point_at, put_object
from tests.factories import make_scene
from tests.pipeline.conftest import write_catalog

SMALL_CHUNKS = {"scenes": 4, "frames": 16, "agents": 64, "traffic_light_faces": 8}


@pytest.fixture(scope="module")
def remote_store(tmp_path_factory):
    """(local copy, its s3:// URL) of a 12-scene store written with tiny chunks (dozens of chunk files per array)."""
    pytest.importorskip("moto.server")
    tmp = tmp_path_factory.mktemp("remote-store")
    with pytest.MonkeyPatch.context() as mp:
        for name, rows in SMALL_CHUNKS.items():
            mp.setitem(writer.ARRAY_CHUNKS, name, rows)
        scenes = [make_scene(n_frames=30, n_tracks=6, seed=i, scene_index=i) for i in range(12)]
        local = Path(write_store(tmp / "scenes.zarr", scenes_to_arrays(scenes)))
    with moto_server() as endpoint, pytest.MonkeyPatch.context() as mp:
        point_at(mp, endpoint, str(tmp / "local-cache"))
        s3 = S3(endpoint, new_bucket(endpoint))
        for f in local.rglob("*"):
            if f.is_file():
                put_object(endpoint, s3.bucket, f"data/scenes.zarr/{f.relative_to(local)}", f.read_bytes())
        yield local, f"s3://{s3.bucket}/data/scenes.zarr", tmp


def _count_requests(store, monkeypatch) -> Counter:
    """Every S3 API call the store's filesystem makes from now on, by operation."""
    fs = store._store._store.fs
    calls: Counter = Counter()
    real = fs._call_s3

    async def counting(method, *args, **kwargs):
        calls[getattr(method, "__name__", str(method))] += 1
        return await real(method, *args, **kwargs)

    monkeypatch.setattr(fs, "_call_s3", counting)
    fs.invalidate_cache()  # listings s3fs kept from opening the store would hide requests
    return calls


def test_planning_a_remote_store_lists_each_array_once(remote_store, monkeypatch):
    local, url, tmp = remote_store
    here = open_store(local)
    n_chunks = {name: len(here.chunk_sizes(name)) for name in SMALL_CHUNKS}
    assert min(n_chunks["frames"], n_chunks["agents"]) >= 20, n_chunks
    store = open_store(url)
    calls = _count_requests(store, monkeypatch)
    catalog = write_catalog(tmp / "catalog.yaml", {"toy": {"store": url}}, ["none"], scenes_per_shard=2)
    cfg = load_catalog(catalog)
    inputs = SourceInputs(stores=(url,), map_pb=None, meta=None)
    import lyftprep.pipeline.plan as plan

    monkeypatch.setattr(plan, "open_store", lambda path: store)  # the instance whose requests are counted
    shards = plan_source_shards(cfg, cfg.sources["toy"], inputs, cfg.noise, None)
    assert len(shards) == 6
    lists = sum(n for op, n in calls.items() if "list" in op.lower())
    per_chunk = sum(n for op, n in calls.items() if "head" in op.lower())
    assert per_chunk == 0, calls
    assert lists <= 3, calls  # frames, agents, traffic_light_faces: one listing each
    # and the sizes are those of the files, chunk by chunk
    for name in ("frames", "agents", "traffic_light_faces"):
        assert store.chunk_sizes(name) == here.chunk_sizes(name)
    gets = sum(n for op, n in calls.items() if "get" in op.lower())
    assert gets <= n_chunks["frames"] + 2, calls  # reading frames for the scenes' row ranges: once per chunk
