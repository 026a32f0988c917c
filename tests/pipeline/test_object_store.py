"""Caches on object storage (issue 13), against a real S3 API on loopback (moto's server, tests/cache/s3.py).

One catalog (a small store and an embedded synthetic source with a map) is built once into a bucket and once into
a local folder; the bucket's objects, the samples read back, a loader epoch and the catalog commands must equal
the local cache's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from lyftprep.catalog import Catalog
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from tests.cache.s3 import S3, digest, moto_server, new_bucket, point_at
from tests.pipeline.conftest import write_catalog, write_small_store
from tests.pipeline.test_build import cache_digest

NOISE = ["none", "idswitch-p0.5-N"]
LYFTPREP = [sys.executable, "-m", "lyftprep"]


def quiet(*_):
    pass


def build(catalog: Path, cache: str, **kw):
    cfg = load_catalog(catalog, cache=cache)
    report = run_build(cfg, workers=kw.pop("workers", 0), progress=False, log=quiet, **kw)
    assert report.failures == []
    return report


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(catalog, local cache, S3) with the same catalog built into both."""
    pytest.importorskip("moto.server")
    tmp = tmp_path_factory.mktemp("objstore")
    store = write_small_store(tmp / "data" / "scenes.zarr", n_scenes=2)
    sources = {"toy": {"store": str(store)}, "syn": {"synthetic": {"scenes": 2, "frames": 40}}}
    catalog = write_catalog(tmp / "catalog.yaml", sources, NOISE)
    with moto_server() as endpoint, pytest.MonkeyPatch.context() as mp:
        point_at(mp, endpoint, str(tmp / "local-cache"))
        s3 = S3(endpoint, new_bucket(endpoint))
        build(catalog, str(tmp / "local"))
        build(catalog, s3.url())
        yield catalog, tmp / "local", s3


def same(a, b) -> bool:
    """Equal tensors, NaN equal to NaN (a speed without a past is NaN)."""
    a, b = a.numpy(), b.numpy()
    return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _local_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _without_paths(raw: bytes) -> dict:
    """An index.json minus what names the cache root (the synthetic source's store, map and meta) and its seal."""
    doc = json.loads(raw)
    for k in ("stores", "map", "meta", "manifest_sha256"):
        doc.pop(k)
    return doc


def test_the_buckets_objects_are_the_local_caches_files(built):
    _, local, s3 = built
    blobs, files = s3.objects(), _local_files(local)
    lock_objects = {k for k in blobs if k.startswith(".locks/")}
    assert lock_objects and set(blobs) - lock_objects == set(files) - {".lock"}
    differ = {k for k in files if k in blobs and blobs[k] != files[k]}
    # BUILD.json holds measured costs, the map raster's attributes its build time (and so its manifest); the
    # synthetic source's index names its inputs (under the cache root)
    raster = next("/".join(k.split("/")[:2]) for k in blobs if k.startswith("maps/"))
    expect = {"BUILD.json", "sources/syn/index/index.json", f"{raster}/zarr.json", f"{raster}/MANIFEST.json"}
    assert differ <= expect and "sources/syn/index/index.json" in differ
    index = "sources/syn/index/index.json"
    assert _without_paths(blobs[index]) == _without_paths(files[index])
    assert any(k.startswith("maps/map_raster_") for k in blobs)
    assert any(k.startswith("inputs/synthetic-") for k in blobs)
    info = json.loads(blobs[index])
    assert info["stores"][0].startswith(s3.url() + "/inputs/synthetic-")  # workers read the store by its URL


def assert_same_samples(remote: Catalog, here: Catalog, source: str, noise: str, inputs: str, step: int = 1) -> None:
    """Every ``step``-th sample of ``ShardDataset`` equal, key by key, from both caches."""
    from lyftprep.torch import ShardDataset

    a = ShardDataset(remote, source=source, noise=noise, inputs=inputs)
    b = ShardDataset(here, source=source, noise=noise, inputs=inputs)
    assert len(a) == len(b) > 0
    for i in range(0, len(a), step):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            assert same(x[k], y[k]), (source, noise, i, k)


def test_samples_from_the_bucket_equal_the_local_caches(built):
    pytest.importorskip("torch")
    catalog, local, s3 = built
    remote, here = Catalog.open(catalog, cache=s3.url()), Catalog.open(catalog, cache=str(local))
    for source in ("toy", "syn"):
        assert_same_samples(remote, here, source, "none", "trackfree")
        assert_same_samples(remote, here, source, "idswitch-p0.5-N", "hybrid", step=5)
    assert remote.agents("syn", "idswitch-p0.5-N").equals(here.agents("syn", "idswitch-p0.5-N"))
    assert remote.tracks("toy", "none").equals(here.tracks("toy", "none"))


def test_the_real_scene_built_into_a_bucket_equals_its_local_build(built, real_sample_dir, tmp_path):
    """The real Lyft sample (and map A): byte-identical shard objects, equal samples."""
    pytest.importorskip("torch")
    _, _, s3 = built
    source = {
        "store": str(real_sample_dir / "single_scene.zarr"),
        "map": str(real_sample_dir / "maps" / "map_a.pb"),
        "meta": str(real_sample_dir / "meta.json"),
    }
    catalog = write_catalog(tmp_path / "catalog.yaml", {"real": source}, ["none", "idswitch-p0.2-N"])
    bucket = S3(s3.endpoint, new_bucket(s3.endpoint))
    build(catalog, str(tmp_path / "local"))
    build(catalog, bucket.url())
    blobs = bucket.objects()
    assert digest(blobs) == cache_digest(tmp_path / "local")  # every shard, manifest and index, byte for byte
    raster = [k for k in blobs if k.startswith("maps/") and "/rgb/c/" in k]
    assert raster and all(blobs[k] == (tmp_path / "local" / k).read_bytes() for k in raster)
    remote, here = Catalog.open(catalog, cache=bucket.url()), Catalog.open(catalog, cache=str(tmp_path / "local"))
    assert_same_samples(remote, here, "real", "none", "trackfree", step=3)
    assert_same_samples(remote, here, "real", "idswitch-p0.2-N", "trackbased", step=10)


def test_verify_and_a_rebuild_from_the_bucket(built):
    catalog, _, s3 = built
    report = verify_catalog(Catalog.open(catalog, cache=s3.url()))
    assert report.faults == [] and report.not_built == [] and report.checked > 20
    again = run_build(load_catalog(catalog, cache=s3.url()), workers=0, progress=False, log=quiet)
    assert again.nothing_to_do


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*LYFTPREP, *args], env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=240
    )


def test_catalog_commands_on_the_bucket_with_a_local_cache_option(built, tmp_path):
    catalog, local, s3 = built
    query = ["catalog", "query", "speed_mps > 1", "--source", "syn", "--noise", "none", "--format", "csv"]
    remote = _cli(*query, "--catalog", str(catalog), "--cache", s3.url(), "--local-cache", str(tmp_path / "lc"))
    here = _cli(*query, "--catalog", str(catalog), "--cache", str(local))
    assert remote.returncode == 0, remote.stderr
    assert remote.stdout == here.stdout and remote.stdout.count("\n") > 10
    assert any((tmp_path / "lc").rglob("*.agents.parquet"))  # the index came through the given local cache
    ls = _cli("catalog", "ls", "--catalog", str(catalog), "--cache", s3.url())
    assert ls.returncode == 0 and "syn" in ls.stdout and "toy" in ls.stdout, ls.stderr
    verify = _cli("verify", "--catalog", str(catalog), "--cache", s3.url(), "--quick")
    assert verify.returncode == 0 and "0 fault(s)" in verify.stdout, verify.stdout + verify.stderr


def test_a_flipped_byte_in_any_object_is_found(built, tmp_path):
    """Every object a reader trusts, data and manifests alike (one flip per output, so none hides another)."""
    catalog, _, s3 = built
    blobs = s3.objects()
    rng = np.random.default_rng(13)

    def flip(key: str) -> None:
        data = bytearray(blobs[key])
        data[int(rng.integers(len(data)))] ^= 0x01
        s3.put(key, bytes(data))

    def first(prefix: str, suffix: str, nth: int = 0) -> str:
        return sorted(k for k in blobs if k.startswith(prefix) and k.endswith(suffix))[nth]

    rounds = [  # one flip per output, and none in an output that an index or manifest flipped with it hides
        [
            first("sources/syn/index/", ".readers.npy"),
            first("sources/toy/static/scenes.s000000", ".features.zarr.zip"),
            first("sources/toy/static/scenes.s000001", ".static.json"),
            first("sources/toy/noise/none/", ".identity.zarr.zip"),
        ],
        [
            "sources/toy/index/index.json",
            first("sources/syn/static/", ".samples.parquet"),
            first("sources/syn/noise/none/", ".identity.json"),
            first("sources/syn/noise/idswitch", ".tracks.parquet"),
            next(k for k in blobs if k.startswith("maps/") and "/rgb/c/" in k),
            next(k for k in blobs if k.startswith("inputs/") and "/agents/" in k and k[-1].isdigit()),
        ],
        [
            first("sources/toy/noise_index/none/", ".parquet"),
            first("sources/syn/noise_index/none/", ".parquet"),
            "sources/syn/noise_index/idswitch-p0.5-N/index.json",
            first("maps/", "/MANIFEST.json"),
            first("inputs/", "/MANIFEST.json"),
        ],
    ]
    try:
        for keys in rounds:
            for key in keys:
                flip(key)
            report = verify_catalog(Catalog.open(catalog, cache=s3.url()))
            found = {p.where for p in report.faults}
            for key in keys:  # a folder's unreadable manifest is reported at the folder
                url = f"{s3.url()}/{key}"
                assert url in found or url.removesuffix("/MANIFEST.json") in found, (key, found)
            assert len(found) == len(keys), found  # nothing else
            for key in keys:
                s3.put(key, blobs[key])
    finally:
        for keys in rounds:
            for key in keys:
                s3.put(key, blobs[key])


def test_a_corrupt_object_is_refused_by_readers_too(built, tmp_path, monkeypatch):
    """A reader's local copy is checked against its manifest: a flipped byte is an error, never a sample."""
    from lyftprep.errors import CacheError
    from lyftprep.shards.samples import SampleReader

    catalog, _, s3 = built
    monkeypatch.setenv("LYFTPREP_LOCAL_CACHE", str(tmp_path / "fresh"))
    key = next(k for k in sorted(s3.keys()) if k.startswith("sources/toy/static/") and k.endswith(".zarr.zip"))
    good = s3.get(key)  # the first shard's: sample 0 is in it
    s3.put(key, good[:100] + bytes([good[100] ^ 1]) + good[101:])
    try:
        reader = SampleReader(Catalog.open(catalog, cache=s3.url()), source="toy", noise="none")
        with pytest.raises(CacheError, match="sha256 differs from its manifest"):
            reader[0]
    finally:
        s3.put(key, good)


def test_a_loader_epoch_from_the_bucket_equals_one_from_a_local_cache(built, tmp_path, monkeypatch):
    """ShardLoader and a torch DataLoader, 2 workers each, a cold local cache with room for three shard files
    beside its indices and map raster (no grace: a reader's file may go between its fetch and its open, or while
    it is open), the shards prefetched in the sampler's order."""
    torch = pytest.importorskip("torch")
    from lyftprep.cache.prefetch import PrefetchSampler
    from lyftprep.torch import EpochSampler, ShardDataset, collate
    from lyftprep.torch.loader import ShardLoader

    catalog, local, s3 = built
    monkeypatch.setenv("LYFTPREP_LOCAL_CACHE", str(tmp_path / "cold"))
    monkeypatch.setenv("LYFTPREP_LOCAL_CACHE_GRACE_S", "0")
    ShardDataset(Catalog.open(catalog, cache=s3.url()), source="syn", noise="idswitch-p0.5-N")  # indices, map
    kept = sum(p.stat().st_size for p in (tmp_path / "cold").rglob("*") if p.is_file())
    largest = max(p.stat().st_size for p in local.rglob("*.zarr.zip"))
    remote = Catalog.open(catalog, cache=s3.url(), local_cache_bytes=kept + 3 * largest)
    ds = ShardDataset(remote, source="syn", noise="idswitch-p0.5-N", inputs="trackfree")
    ref = ShardDataset(Catalog.open(catalog, cache=str(local)), source="syn", noise="idswitch-p0.5-N")

    def epoch(loader) -> list[dict]:
        return [{k: v.clone() for k, v in b.items()} for b in loader]

    order = list(EpochSampler(len(ds), batch_size=4, seed=5))
    expect = [collate([ref[i] for i in order[k : k + 4]]) for k in range(0, len(order), 4)]
    prefetching = PrefetchSampler(EpochSampler(len(ds), batch_size=4, seed=5), ds, remote, ahead=2)
    with ShardLoader(ds, 4, sampler=prefetching, workers=2) as loader:
        got = epoch(loader)
    dl = torch.utils.data.DataLoader(ds, batch_size=4, sampler=prefetching, num_workers=2, collate_fn=collate)
    for batches in (got, epoch(dl)):
        assert len(batches) == len(expect)
        for a, b in zip(batches, expect):
            assert a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    assert prefetching.fetched > 0


def test_training_and_scoring_from_the_bucket_prefetch_the_shards(built, tmp_path, monkeypatch):
    """``train`` and ``evaluate`` (what ``lyftprep train`` / ``evaluate`` run) read the bucket through a cold local
    cache with the shards of each pass fetched ahead of the readers, and train as a local cache does."""
    pytest.importorskip("torch")
    from lyftprep.cache import prefetch
    from lyftprep.torch import evaluate as evaluate_module
    from lyftprep.torch import train as train_module
    from lyftprep.torch.config import TrainConfig

    catalog, local, s3 = built
    monkeypatch.setenv("LYFTPREP_LOCAL_CACHE", str(tmp_path / "cold"))
    fetched: list[int] = []

    class Counting(prefetch.PrefetchSampler):
        def stop(self) -> None:
            super().stop()
            fetched.append(self.fetched)

    monkeypatch.setattr(prefetch, "PrefetchSampler", Counting)
    cfg = dict(catalog=str(catalog), source="syn", backbone="tiny", width=8, blocks=1, head_channels=16,
               batch_size=4, epochs=1, max_steps=3, checkpoint_every=0, log_every=0, threads=1)  # fmt: skip
    remote = train_module.train(TrainConfig(out=str(tmp_path / "remote"), cache=s3.url(), **cfg), log=quiet)
    assert fetched and fetched[-1] > 0  # the training pass's shards came through the prefetch thread
    before = len(fetched)
    here = train_module.train(TrainConfig(out=str(tmp_path / "local"), cache=str(local), **cfg), log=quiet)
    assert not any(fetched[before:])  # a local cache: nothing to prefetch
    assert remote.last_loss == here.last_loss and remote.steps == here.steps

    fetched.clear()
    monkeypatch.setenv("LYFTPREP_LOCAL_CACHE", str(tmp_path / "cold-again"))
    table = evaluate_module.evaluate(
        str(tmp_path / "remote" / train_module.CHECKPOINT), noise=["none"], source="syn", allow_train_source=True,
        log=quiet,
    )  # fmt: skip
    assert table.height > 0 and fetched and fetched[-1] > 0


def test_gc_on_the_bucket_removes_what_no_fingerprint_references(built, tmp_path):
    """On a bucket of its own (the module's shared bucket stays whole, whatever order the tests run in)."""
    from lyftprep.pipeline.gc import collect_garbage

    catalog, _, shared = built
    s3 = S3(shared.endpoint, new_bucket(shared.endpoint))
    url = s3.url()
    build(catalog, url)
    fewer = tmp_path / "fewer.yaml"  # the same catalog without its second noise setting
    doc = yaml.safe_load(catalog.read_text())
    doc["noise"]["settings"] = ["none"]
    fewer.write_text(yaml.safe_dump(doc))
    before = s3.keys()
    garbage = collect_garbage(load_catalog(fewer, cache=url), log=quiet)
    after = s3.keys()
    gone = {k for k in set(before) - set(after) if not k.startswith(".locks/")}  # gc took the lock too
    assert gone and len(gone) == garbage.total_files and all("idswitch-p0.5-N" in k for k in gone)
    assert verify_catalog(Catalog.open(fewer, cache=url)).faults == []
