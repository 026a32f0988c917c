"""A shard file fetched from a bucket is checked against the size and sha256 its source's index records
(``index.json``'s ``files``), so a cold epoch reads no manifest (issue 25): counted through the proxy of
tests/cache/proxy.py in front of moto. A file replaced since the index was read (a rebuild) is checked against
its manifest read anew and fetched as it is now; a corrupt one is still refused; an index without the records
(written before they were) still reads, through the manifests."""

from __future__ import annotations

import hashlib
import json
import os

import pytest

from lyftprep.cache import layout
from lyftprep.cache.manifest import seal
from lyftprep.catalog import Catalog
from lyftprep.errors import CacheError
from tests.cache.bucket_epoch import NOISE, SOURCE, build_into, through, upload, write_bucket_catalog
from tests.cache.proxy import delaying_proxy, fetch_stats
from tests.cache.s3 import S3, moto_server, new_bucket, point_at

SCENES = 3  # one shard each


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(catalog, moto endpoint, proxy URL, the local build every test uploads into a fresh bucket of its own)."""
    pytest.importorskip("moto.server")
    tmp = tmp_path_factory.mktemp("index-records")
    catalog = write_bucket_catalog(tmp, SCENES)
    with moto_server() as endpoint, delaying_proxy(endpoint) as proxy, pytest.MonkeyPatch.context() as mp:
        point_at(mp, endpoint, str(tmp / "unused-local-cache"))
        build_into(S3(endpoint, new_bucket(endpoint)), catalog, tmp)
        yield catalog, endpoint, proxy, tmp / "built"


@pytest.fixture
def bucket(built, tmp_path):
    """(S3 of a fresh bucket holding the build, a function opening the catalog on it, the proxy URL)."""
    catalog, endpoint, proxy, local = built
    s3 = S3(endpoint, new_bucket(endpoint))
    upload(s3, local)

    def open_catalog() -> Catalog:
        return Catalog.open(through(catalog, proxy), cache=s3.url(), local_cache=str(tmp_path / "lc"),
                            local_cache_bytes=10**9)  # fmt: skip

    return s3, open_catalog, proxy


def _keys(cat: Catalog, paths) -> list[str]:
    folder = cat.fs.mirror.folder(cat.fs.root)
    return [os.path.relpath(p, folder).replace(os.sep, "/") for p in paths]


def _shard_files(cat: Catalog) -> tuple[list[str], list[str]]:
    """(reader paths of every shard file an epoch reads, their cache keys)."""
    static, identity = cat.shard_paths(SOURCE, NOISE)
    paths = [*static, *identity]
    return paths, _keys(cat, paths)


def _reseal(s3: S3, key: str, edit) -> None:
    doc = json.loads(s3.get(key))
    edit(doc)
    s3.put(key, json.dumps(seal(doc), indent=1, sort_keys=True).encode())


def test_a_cold_fetch_reads_no_manifest_when_the_index_records_the_files(bucket):
    s3, open_catalog, proxy = bucket
    cat = open_catalog()
    paths, keys = _shard_files(cat)
    assert len(paths) == 2 * SCENES
    for shard in cat.source_index(SOURCE).shards:  # the records are the objects' own size and sha256
        (part, rec), = shard["files"].items()  # fmt: skip
        key = layout.part_key(SOURCE, "static", None, shard["key"], shard["fingerprint"], part)
        data = s3.get(key)
        assert rec == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    fetch_stats(proxy, reset=True)
    for path in paths:
        cat.shard_fetch(path)
        assert os.path.isfile(path)
    stats = fetch_stats(proxy)
    assert sorted(stats["gets"]) == sorted(f"{s3.bucket}/cache/{k}" for k in keys)  # no manifest among them
    assert stats["requests"] == len(paths)  # one GET a file, nothing else


def test_a_file_rebuilt_since_the_index_was_read_is_fetched_as_its_manifest_now_says(bucket):
    s3, open_catalog, proxy = bucket
    cat = open_catalog()
    paths, keys = _shard_files(cat)
    key = keys[0]
    rebuilt = s3.get(key) + b"rebuilt"  # the same name, other bytes: what the index recorded no longer holds
    s3.put(key, rebuilt)
    manifest_key, name = layout.manifest_of(key)

    def record(doc: dict) -> None:
        doc["files"][name] = {"bytes": len(rebuilt), "sha256": hashlib.sha256(rebuilt).hexdigest()}

    _reseal(s3, manifest_key, record)
    fetch_stats(proxy, reset=True)
    cat.shard_fetch(paths[0])
    with open(paths[0], "rb") as fh:
        assert fh.read() == rebuilt
    gets = fetch_stats(proxy)["gets"]
    assert gets[f"{s3.bucket}/cache/{manifest_key}"][0] == 1  # the mismatch read the manifest, once
    assert gets[f"{s3.bucket}/cache/{key}"][0] == 2  # the copy refused, then the rebuilt one
    os.remove(paths[0])
    fetch_stats(proxy, reset=True)
    cat.shard_fetch(paths[0])  # again: the manifest's record now, not the index's stale one
    assert fetch_stats(proxy)["gets"] == {f"{s3.bucket}/cache/{key}": [1, len(rebuilt)]}


def test_a_corrupt_file_is_refused_and_leaves_no_copy(bucket):
    s3, open_catalog, _ = bucket
    cat = open_catalog()
    paths, keys = _shard_files(cat)
    data = bytearray(s3.get(keys[1]))
    data[len(data) // 2] ^= 0xFF  # same size, another sha256; its manifest and the index still name the original
    s3.put(keys[1], bytes(data))
    with pytest.raises(CacheError, match=r"sha256 differs from its manifest"):
        cat.shard_fetch(paths[1])
    assert not os.path.exists(paths[1])
    folder = os.path.dirname(paths[1])
    assert not [n for n in os.listdir(folder) if n.startswith(".tmp-")]


def test_an_index_without_the_records_still_reads_through_the_manifests(bucket):
    s3, open_catalog, proxy = bucket

    def strip(doc: dict) -> None:
        for shard in doc["shards"]:
            del shard["files"]

    _reseal(s3, f"{layout.index_prefix(SOURCE)}/{layout.INDEX_MANIFEST}", strip)
    _reseal(s3, f"{layout.noise_index_prefix(SOURCE, NOISE)}/{layout.INDEX_MANIFEST}", strip)
    cat = open_catalog()
    assert all("files" not in s for s in cat.source_index(SOURCE).shards)
    paths, keys = _shard_files(cat)
    fetch_stats(proxy, reset=True)
    for path in paths:
        cat.shard_fetch(path)
        assert os.path.isfile(path)
    stats = fetch_stats(proxy)
    manifests = {f"{s3.bucket}/cache/{layout.manifest_of(k)[0]}" for k in keys}
    assert len(manifests) == len(paths)  # each file has its own manifest (static, the setting's identity)
    assert set(stats["gets"]) == manifests | {f"{s3.bucket}/cache/{k}" for k in keys}
    assert stats["requests"] == 2 * len(paths)  # a manifest's read is one GET too (no HEAD before it)
