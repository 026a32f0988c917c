"""One storage interface, two storages: a local folder and an fsspec URL (the in-memory filesystem here; S3 in
tests/pipeline/test_object_store*.py) behave the same for everything a cache does."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import uuid

import pytest

from lyftprep.cache.fs import LocalCacheFS
from lyftprep.cache.manifest import (
    StageOutput,
    seal,
    seal_intact,
    verify_folder_output,
    verify_manifest,
    write_folder_manifest,
)
from lyftprep.cache.options import StorageOptions
from lyftprep.cache.remote import RemoteCacheFS
from lyftprep.cache.storage import open_cache_fs
from lyftprep.errors import CacheError, CatalogError
from lyftprep.pipeline.config import load_catalog
from tests.pipeline.conftest import write_catalog


@pytest.fixture(params=["local", "memory"])
def fs(request, tmp_path):
    if request.param == "local":
        return open_cache_fs(str(tmp_path / "cache"))
    return open_cache_fs(f"memory://cache-{uuid.uuid4().hex}", local_cache=str(tmp_path / "local-copies"))


def test_files_listings_and_removal(fs):
    fs.write_json("a/b/x.json", {"k": 1})
    fs.write_bytes("a/b/y.bin", b"12345")
    fs.write_bytes("a/c/z.bin", b"1")
    fs.append_line("ledger.jsonl", "one")
    fs.append_line("ledger.jsonl", "two")
    assert fs.read_json("a/b/x.json") == {"k": 1} and fs.read_json("a/b/none.json") is None
    assert fs.read_bytes("ledger.jsonl") == b"one\ntwo\n"
    assert fs.listdir("a/b") == {"x.json": len(json.dumps({"k": 1}, indent=1)), "y.bin": 5}
    assert fs.listdir("nothing") == {} and fs.subfolders("a") == ["b", "c"]
    assert dict(fs.walk("a")) == {"a/b/x.json": fs.size("a/b/x.json"), "a/b/y.bin": 5, "a/c/z.bin": 1}
    assert fs.size("a/b/y.bin") == 5 and fs.size("a/b/nope") is None and fs.exists("a/b/y.bin")
    assert fs.sha256("a/b/y.bin") == hashlib.sha256(b"12345").hexdigest() and fs.sha256("nope") is None
    fs.delete("a/b/y.bin")
    fs.delete("a/b/y.bin")  # gone already: fine
    assert not fs.exists("a/b/y.bin")
    fs.delete_tree("a")
    assert dict(fs.walk("a")) == {}


def test_a_stage_output_is_staged_committed_then_named_by_its_manifest(fs):
    out = StageOutput(fs, "sources/s/static", "st.s000000-000000", "static", "f" * 64)
    staging = out.staging("samples.parquet")
    with open(staging, "wb") as fh:
        fh.write(b"rows")
    assert all(n.startswith(".tmp-") for n in fs.listdir("sources/s/static"))  # nothing final before the commit
    out.add("samples.parquet", staging)
    assert not os.path.exists(staging)
    m = out.publish({"samples": 1})
    assert seal_intact(m) and verify_manifest(fs, out.manifest_key, "f" * 64) == []
    local = fs.local(out.key("samples.parquet"))
    assert open(local, "rb").read() == b"rows"
    assert verify_manifest(fs, out.manifest_key, "e" * 64)[0].problem.startswith("fingerprint differs")


def test_a_remote_copy_must_match_its_manifest(tmp_path):
    fs = RemoteCacheFS(f"memory://c-{uuid.uuid4().hex}", local_cache=str(tmp_path / "copies"))
    out = StageOutput(fs, "sources/s/static", "st.s000000-000000", "static", "a" * 64)
    staging = out.staging("agents.parquet")
    open(staging, "wb").write(b"agents")
    out.add("agents.parquet", staging)
    key = out.key("agents.parquet")
    with pytest.raises(CacheError, match="not named by its manifest"):
        fs.local(key)  # no manifest yet: an unfinished output is never read
    out.publish({"agents": 1})
    fs.write_bytes(key, b"agentz")  # damaged after the manifest
    with pytest.raises(CacheError, match="sha256 differs from its manifest"):
        fs.local(key)
    assert not os.path.exists(fs.reader_path(key))  # nothing wrong is kept
    fs.write_bytes(key, b"agents")
    fs.reader_fetch(fs.reader_path(key))
    assert open(fs.reader_path(key), "rb").read() == b"agents"


def test_folder_outputs_publish_verify_and_copy(fs, tmp_path):
    staged = fs.staging_folder("maps/r.zarr")
    os.makedirs(os.path.join(staged, "rgb", "c"))
    open(os.path.join(staged, "rgb", "c", "0"), "wb").write(b"tile")
    open(os.path.join(staged, "zarr.json"), "w").write("{}")
    write_folder_manifest(staged, "map_raster", "fp", {})
    fs.publish_folder(staged, "maps/r.zarr")
    assert not os.path.exists(staged) and verify_folder_output(fs, "maps/r.zarr") == []
    local = fs.local_folder("maps/r.zarr")
    assert open(os.path.join(local, "rgb", "c", "0"), "rb").read() == b"tile"
    fs.write_bytes("maps/r.zarr/extra", b"?")
    assert [p.problem for p in verify_folder_output(fs, "maps/r.zarr")] == ["not listed in the manifest"]
    assert verify_folder_output(fs, "maps/none")[0].problem == "missing folder"


def test_manifest_seal():
    m = seal({"fingerprint": "x", "files": {}})
    assert seal_intact(m) and not seal_intact({**m, "fingerprint": "y"}) and seal_intact({"fingerprint": "old"})


def test_storage_options_never_show_their_values(tmp_path):
    opts = StorageOptions({"key": "AKIA-SECRET", "secret": "hush"})
    fs = RemoteCacheFS("memory://x", opts)
    for text in (repr(opts), str(opts), repr(fs), repr(pickle.loads(pickle.dumps(opts)))):
        assert "AKIA-SECRET" not in text and "hush" not in text
    assert pickle.loads(pickle.dumps(opts)) == opts and dict(opts)["key"] == "AKIA-SECRET"
    with pytest.raises(TypeError):
        json.dumps(opts)
    assert isinstance(open_cache_fs(str(tmp_path)), LocalCacheFS)
    assert isinstance(open_cache_fs(f"file://{tmp_path}"), LocalCacheFS)


def test_catalog_storage_options_and_cache_urls(tmp_path):
    catalog = write_catalog(tmp_path / "c.yaml", {"s": {"synthetic": {"scenes": 1}}}, ["none"], cache="s3://b/p")
    doc = catalog.read_text()
    cfg = load_catalog(catalog)
    assert cfg.cache == "s3://b/p" and cfg.cache_is_url and dict(cfg.storage_options) == {}
    catalog.write_text(doc + "storage_options:\n  anon: false\n  client_kwargs: {endpoint_url: 'http://h:9000'}\n")
    cfg = load_catalog(catalog, storage_options={"profile": "p"})
    assert dict(cfg.storage_options) == {"anon": False, "client_kwargs": {"endpoint_url": "http://h:9000"},
                                         "profile": "p"}  # fmt: skip
    assert "h:9000" not in repr(cfg)
    catalog.write_text(doc + "storage_options: [1]\n")
    with pytest.raises(CatalogError, match="key 'storage_options': expected a mapping"):
        load_catalog(catalog)
    catalog.write_text(doc + "storage_options:\n  client_kwargs: {1: x}\n")
    with pytest.raises(CatalogError, match=r"key 'storage_options\.client_kwargs': option names must be"):
        load_catalog(catalog)
    with pytest.raises(CatalogError, match="name a bucket"):
        load_catalog(catalog.with_name("c.yaml"), cache="s3://")
