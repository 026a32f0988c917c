"""Random access to a few samples from a bucket (issue 25) reads each sample's byte ranges, not whole shards:
moto's S3 API on loopback behind the counting proxy (tests/cache/proxy.py), shards of ~100 samples. The bytes
fetched for a handful of random samples stay far below one shard, nothing lands in the local cache, and every
sample equals what the whole-file path (and a local cache) reads."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.catalog import Catalog
from tests.cache.bucket_epoch import NOISE, READ_PARTS, SOURCE, build_into, epoch_parts, through, write_bucket_catalog
from tests.cache.proxy import delaying_proxy, fetch_stats
from tests.cache.s3 import S3, moto_server, new_bucket, point_at

SCENES, FRAMES = 2, 110  # one shard a scene


@pytest.fixture(scope="module")
def bucket(tmp_path_factory):
    pytest.importorskip("moto.server")
    pytest.importorskip("torch")
    tmp = tmp_path_factory.mktemp("ranged")
    catalog = write_bucket_catalog(tmp, SCENES, frames=FRAMES)
    with moto_server() as endpoint, delaying_proxy(endpoint) as proxy, pytest.MonkeyPatch.context() as mp:
        point_at(mp, endpoint, str(tmp / "unused-local-cache"))
        s3 = S3(endpoint, new_bucket(endpoint))
        build_into(s3, catalog, tmp)
        yield through(catalog, proxy), s3, proxy, tmp


def _same(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_few_random_samples_read_their_byte_ranges_and_equal_the_whole_file_reads(bucket, tmp_path):
    from lyftprep.torch import ShardDataset

    catalog, s3, proxy, tmp = bucket
    parts = epoch_parts(s3)
    shard_bytes = {}  # a shard's two files a sample reads, by shard name
    for key, n in parts.items():
        shard = key.rsplit("/", 1)[-1].split(".")[1]  # scenes.<shard>.<fp>.<part>
        shard_bytes[shard] = shard_bytes.get(shard, 0) + n
    assert len(shard_bytes) == SCENES
    smallest = min(shard_bytes.values())

    def dataset(reads: str, local: str) -> ShardDataset:
        cat = Catalog.open(catalog, cache=s3.url(), local_cache=str(tmp_path / local))
        return ShardDataset(cat, source=SOURCE, noise=NOISE, inputs="trackfree", reads=reads)

    ranged = dataset("auto", "ranged")
    rng = np.random.default_rng(7)
    picks = [int(i) for i in rng.choice(len(ranged), size=5, replace=False)]
    fetch_stats(proxy, reset=True)
    got = [ranged[i] for i in picks]
    gets = {k: v for k, v in fetch_stats(proxy, reset=True)["gets"].items() if k.endswith(READ_PARTS)}
    fetched = sum(v[1] for v in gets.values())
    assert gets and fetched <= 0.25 * smallest, (fetched, smallest)  # a few % of a shard a sample
    assert all(v[1] < v[0] * parts[k.split("/", 2)[2]] for k, v in gets.items())  # no GET of a whole file
    assert not [p for p in (tmp_path / "ranged").rglob("*") if p.name.endswith(READ_PARTS)]  # nothing fetched whole

    whole = dataset("whole", "whole")
    local = ShardDataset(Catalog.open(catalog, cache=str(tmp / "built")), source=SOURCE, noise=NOISE)
    for i, sample in zip(picks, got):
        assert _same(sample, whole[i]) and _same(sample, local[i]), i
    gets = {k: v for k, v in fetch_stats(proxy, reset=True)["gets"].items() if k.endswith(READ_PARTS)}
    assert sum(v[1] for v in gets.values()) >= smallest  # the whole-file path fetched whole shards

    # a pass over whole shards (epoch_sampler) switches an "auto" dataset to fetching whole shards
    sampler = ranged.epoch_sampler(4, shuffle=False)
    assert ranged.reader.reads == "whole" and sampler.order == "uniform"
    sampler.stop()


def test_a_ranged_read_of_a_damaged_shard_index_is_an_error(bucket, tmp_path):
    """What a ranged read checks (it cannot check the file's sha256): a flipped byte in an array's shard index
    fails its crc32c, naming the file and the array, instead of returning a sample."""
    from lyftprep.errors import CacheError
    from lyftprep.shards.arrays import parse_layout
    from lyftprep.shards.files import shard_files
    from lyftprep.torch import ShardDataset

    catalog, s3, _, tmp = bucket
    key = next(k for k in sorted(epoch_parts(s3)) if "/static/" in k)  # the first shard's features: sample 0
    local = tmp / "built" / key
    with shard_files().open(str(local), parse_layout) as entry:
        layout = entry.parsed
    good = s3.get(key)
    bad = bytearray(good)
    for a in layout.arrays.values():  # every array's index (whichever arrays a sample reads)
        bad[a.offset + a.size - 4 - 16 * layout.n_samples + 3] ^= 1  # inside the index, before its checksum
    s3.put(key, bytes(bad))
    try:
        cat = Catalog.open(catalog, cache=s3.url(), local_cache=str(tmp_path / "lc"))
        ds = ShardDataset(cat, source=SOURCE, noise=NOISE, inputs="trackfree")
        with pytest.raises(CacheError, match=r"array '.+'.*index checksum mismatch"):
            ds[0]
    finally:
        s3.put(key, good)
