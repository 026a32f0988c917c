"""One manifest format for every output (issue 23), versioned: older manifests read, newer ones refused."""

from __future__ import annotations

import json

import pytest

from lyftprep.cache import layout
from lyftprep.cache.fs import LocalCacheFS
from lyftprep.cache.manifest import (
    MANIFEST_VERSION,
    StageOutput,
    folder_is_current,
    read_folder_manifest,
    read_manifest,
    seal,
    seal_intact,
    write_folder_manifest,
)
from lyftprep.errors import CacheError


def test_shard_and_folder_manifests_share_the_format(tmp_path):
    fs = LocalCacheFS(str(tmp_path / "cache"), fsync=False)
    out = StageOutput(fs, "sources/s/static", "sh", "static", "f" * 24)
    staging = out.staging("samples.parquet")
    open(staging, "wb").write(b"rows")
    out.add("samples.parquet", staging)
    shard = out.publish({"samples": 1})
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "a").write_bytes(b"tile")
    written = write_folder_manifest(folder, "map_raster", "g" * 24, {"tiles": 1})
    common = {"manifest_version", "stage", "fingerprint", "rows", "files", "bytes", "manifest_sha256"}
    assert common <= set(shard) and common <= set(written)
    assert shard["manifest_version"] == written["manifest_version"] == MANIFEST_VERSION
    assert read_manifest(fs, out.manifest_key)["files"] == shard["files"]
    assert read_folder_manifest(folder) == written and folder_is_current(folder, "g" * 24)
    assert seal_intact(written) and written["files"] == {"a": {"bytes": 4, "sha256": written["files"]["a"]["sha256"]}}


def test_a_manifest_without_a_version_is_read_and_a_newer_one_refused(tmp_path):
    fs = LocalCacheFS(str(tmp_path), fsync=False)
    old = seal({"stage": "map_raster", "fingerprint": "x", "rows": {}, "files": {}, "bytes": 0})
    fs.write_json("maps/r.zarr/MANIFEST.json", old)
    assert read_manifest(fs, "maps/r.zarr/MANIFEST.json")["fingerprint"] == "x"
    assert folder_is_current(tmp_path / "maps" / "r.zarr", "x")
    newer = {**old, "manifest_version": MANIFEST_VERSION + 1}
    (tmp_path / "maps" / "r.zarr" / layout.FOLDER_MANIFEST).write_text(json.dumps(newer))
    with pytest.raises(CacheError, match=r"MANIFEST\.json.*newer lyftprep"):
        read_manifest(fs, "maps/r.zarr/MANIFEST.json")
    with pytest.raises(CacheError, match="newer lyftprep"):
        read_folder_manifest(tmp_path / "maps" / "r.zarr")
    fs.write_json("k.json", {"fingerprint": "x"})  # no file list: not a manifest
    assert read_manifest(fs, "k.json") is None and read_manifest(fs, "missing.json") is None
