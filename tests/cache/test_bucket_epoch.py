"""Training from a bucket ten times bigger than the local cache's bound (issue 25), against moto's S3 API on
loopback behind a counting proxy (tests/cache/proxy.py): two shuffled epochs of the sampler
``ShardDataset.epoch_sampler`` picks, through ``ShardLoader`` with 2 workers, fetch every shard file once per
epoch (within 1.1× of the shard bytes an epoch reads, and no request but their GETs: no manifest read) and
the local cache never holds more than 1.1× its bound:
the bytes of its files and their allocated blocks. (Evicted files that a worker still has open until its next
read hold blocks beyond that; bench_bucket_epoch.py reports that figure, which this test does not bound.) Counts
only: ``benchmarks/bench_bucket_epoch.py`` times the same scenario. The bucket's objects are a local build
uploaded (the same objects a build into the bucket writes; a fraction of its time on a loaded machine)."""

from __future__ import annotations

import pytest

from lyftprep.catalog import Catalog
from lyftprep.errors import CacheError
from tests.cache.bucket_epoch import NOISE, SOURCE, build_into, epoch_parts, run_epochs, through, write_bucket_catalog
from tests.cache.proxy import delaying_proxy
from tests.cache.s3 import S3, moto_server, new_bucket, point_at

SCENES = 100  # one shard each


@pytest.fixture(scope="module")
def bucket(tmp_path_factory):
    """(catalog read through the proxy, S3, proxy URL, a scratch folder): the catalog built into a bucket."""
    pytest.importorskip("moto.server")
    pytest.importorskip("torch")
    tmp = tmp_path_factory.mktemp("bucket-epoch")
    catalog = write_bucket_catalog(tmp, SCENES)
    with moto_server() as endpoint, delaying_proxy(endpoint) as proxy, pytest.MonkeyPatch.context() as mp:
        point_at(mp, endpoint, str(tmp / "unused-local-cache"))
        s3 = S3(endpoint, new_bucket(endpoint))
        build_into(s3, catalog, tmp)
        yield through(catalog, proxy), s3, proxy, tmp


def test_two_shuffled_epochs_fetch_each_shard_once_and_stay_within_the_bound(bucket):
    catalog, s3, proxy, tmp = bucket
    parts = epoch_parts(s3)
    assert len(parts) == 2 * SCENES  # features and identity part of every shard
    total = sum(parts.values())
    bound = total // 10
    run = run_epochs(catalog, s3.url(), proxy, str(tmp / "local"), bound, epochs=2, workers=2, batch_size=2)
    assert run.order == "shard_blocks" and 1 <= run.window < SCENES // 10  # 10 shards' bound: two blocks fit
    assert len(run.epochs) == 2
    for epoch in run.epochs:
        assert epoch.samples == run.per_epoch
        assert epoch.shards_fetched == len(parts)  # every shard file, in each epoch
        assert epoch.shard_bytes <= 1.1 * total, (epoch.shard_bytes / total, epoch.shard_gets)
        # the cold first epoch too: one GET a shard file and nothing else (the index records each file's size and
        # sha256, and the workers have the records: no manifest read, no HEAD)
        assert epoch.requests == epoch.shard_gets, (epoch.requests, epoch.shard_gets)
    assert run.usage_samples >= 10
    assert run.max_files <= 1.1 * bound and run.max_listed_disk <= 1.1 * bound, (
        run.max_files / bound,
        run.max_listed_disk / bound,
    )


def test_epoch_sampler_is_shard_aware_only_where_the_shards_exceed_the_local_bound(bucket, tmp_path):
    from lyftprep.cache.prefetch import PrefetchSampler
    from lyftprep.torch import EpochSampler, ShardDataset

    catalog, s3, _, _ = bucket
    total = sum(epoch_parts(s3).values())

    def sampler(bound: int, **kw):
        cat = Catalog.open(catalog, cache=s3.url(), local_cache=str(tmp_path / "lc"), local_cache_bytes=bound)
        return ShardDataset(cat, source=SOURCE, noise=NOISE).epoch_sampler(4, seed=1, **kw)

    roomy = sampler(10 * total)
    assert isinstance(roomy, PrefetchSampler) and roomy.order == "uniform"  # everything fits: uniform, prefetched
    tight = sampler(total // 10)
    assert isinstance(tight, PrefetchSampler) and tight.order == "shard_blocks" and tight.window >= 1
    assert sampler(total // 10, order="uniform").order == "uniform"  # still available
    assert sampler(total // 10, window=3).window == 3
    ordered = sampler(total // 10, shuffle=False)
    assert ordered.order == "uniform" and ordered.rank_indices(0)[:100].tolist() == list(range(100))  # evaluation
    with pytest.raises(CacheError, match=r"local cache .* holds fewer than"):
        sampler(total // 200)
    with pytest.raises(ValueError, match="order"):
        sampler(total, order="random")
    assert type(roomy.sampler) is EpochSampler
