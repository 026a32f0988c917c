"""The lock before every publish (issue 23): a build whose cache lock is taken over in the middle stops at its next
publish, and nothing is published after the takeover — no manifest, index or BUILD.json — on a local cache and on
an S3 bucket (moto's server on loopback).

The takeover happens inside the build, right after its first shard manifest is published (a hook on
``StageOutput.publish``; the build runs its tasks in-process, the same task code a Dask worker runs): on a local
cache the lock file is replaced and locked by another holder (what a second machine does on a shared filesystem
whose fcntl locks do not reach it), on a bucket another build takes the lock over as if it had expired.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import pytest

from lyftprep.cache import manifest as manifest_mod
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.lock import file_lock
from lyftprep.errors import LockLost
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from tests.cache.s3 import S3, moto_server, new_bucket, point_at

PUBLISHED = ("BUILD.json", "ledger.jsonl", "index.json", "MANIFEST.json")


def is_published(key: str) -> bool:
    """A key a publish writes: a shard's manifest (``<shard>.<stage>.json``), an index, BUILD.json, the ledger."""
    name = key.rsplit("/", 1)[-1]
    return name in PUBLISHED or (key.startswith("sources/") and name.endswith(".json"))


class Publishes:
    """Every publish that went through the storage (after its check), in order, and the takeover's place in it."""

    def __init__(self, monkeypatch) -> None:
        self.keys: list[str] = []
        self.at_takeover: int | None = None
        real = CacheFS.write_json

        def write_json(fs, key, obj):
            real(fs, key, obj)
            self.keys.append(key)

        monkeypatch.setattr(CacheFS, "write_json", write_json)

    def after_takeover(self) -> list[str]:
        assert self.at_takeover is not None, "the takeover never happened"
        return self.keys[self.at_takeover :]


def take_over_after_first_manifest(monkeypatch, publishes: Publishes, take_over) -> None:
    """Run ``take_over()`` once, right after the build's first shard manifest is published."""
    real = manifest_mod.StageOutput.publish

    def publish(self, rows, extra=None):
        out = real(self, rows, extra)
        if publishes.at_takeover is None and self.stage != "index":
            take_over()
            publishes.at_takeover = len(publishes.keys)
        return out

    monkeypatch.setattr(manifest_mod.StageOutput, "publish", publish)


def an_hour_ahead() -> float:
    """The clock of a build that takes the lock over: to it the running build's lock has expired."""
    return time.time() + 3600


def build(catalog: Path, cache: str):
    return run_build(load_catalog(catalog, cache=cache), workers=0, progress=False, log=lambda *_: None)


def local_state(root: Path) -> dict[str, tuple[int, int, int]]:
    """(inode, mtime, size) of every published file: a rewrite (a new inode from the rename) shows."""
    out = {}
    for p in root.rglob("*"):
        key = str(p.relative_to(root))
        if p.is_file() and is_published(key):
            st = p.stat()
            out[key] = (st.st_ino, st.st_mtime_ns, st.st_size)
    return out


def test_a_local_build_whose_lock_is_taken_over_publishes_nothing_more(small_catalog, monkeypatch):
    cache = small_catalog.parent / "cache"
    publishes = Publishes(monkeypatch)
    snapshot: dict = {}
    with contextlib.ExitStack() as other:

        def take_over() -> None:
            os.remove(cache / ".lock")  # the lock file replaced: the next holder locks a new one
            other.enter_context(file_lock(str(cache), wait=False))
            snapshot.update(local_state(cache))

        take_over_after_first_manifest(monkeypatch, publishes, take_over)
        with pytest.raises(LockLost, match=r"lost the cache lock .*\.lock now names pid"):
            build(small_catalog, str(cache))
        assert publishes.after_takeover() == [] and len(publishes.keys) == 1  # the first shard manifest only
        assert local_state(cache) == snapshot  # nothing written, rewritten or removed since
        assert not (cache / "sources" / "toy" / "index" / "index.json").exists()
        assert not (cache / "BUILD.json").exists()
    monkeypatch.undo()
    r = build(small_catalog, str(cache))  # the other holder is gone: the rerun finishes the build
    assert r.failures == [] and r.indices_written and build(small_catalog, str(cache)).nothing_to_do


@pytest.fixture(scope="module")
def endpoint():
    pytest.importorskip("moto.server")
    with moto_server() as url:
        yield url


def bucket_state(s3: S3) -> dict[str, tuple[str, object]]:
    """(ETag, LastModified) of every published object."""
    import boto3

    from tests.cache.s3 import _creds

    client = boto3.client("s3", endpoint_url=s3.endpoint, **_creds())
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=s3.bucket, Prefix="cache/"):
        for item in page.get("Contents", []):
            key = item["Key"].removeprefix("cache/")
            if is_published(key):
                out[key] = (item["ETag"], item["LastModified"])
    return out


def test_a_build_on_a_bucket_whose_lock_is_taken_over_publishes_nothing_more(
    small_catalog, endpoint, monkeypatch, tmp_path
):
    from lyftprep.cache.objlock import ObjectLock
    from lyftprep.cache.remote import RemoteCacheFS

    point_at(monkeypatch, endpoint, str(tmp_path / "local-cache"))
    monkeypatch.setenv("LYFTPREP_LOCK_TTL_S", "600")  # the heartbeat never finds the loss first: the checks do
    s3 = S3(endpoint, new_bucket(endpoint))
    publishes = Publishes(monkeypatch)
    snapshot: dict = {}
    later = ObjectLock(RemoteCacheFS(s3.url()), clock=an_hour_ahead)  # sees the lock as expired

    def take_over() -> None:
        later.acquire(log=lambda *_: None, wait=False)
        assert later.took_over is not None  # it replaced the running build's live generation
        snapshot.update(bucket_state(s3))

    take_over_after_first_manifest(monkeypatch, publishes, take_over)
    try:
        with pytest.raises(LockLost, match=r"lost the cache lock of s3://.*\(taken over by pid"):
            build(small_catalog, s3.url())
        assert publishes.after_takeover() == [] and len(publishes.keys) == 1
        assert bucket_state(s3) == snapshot
        keys = s3.keys()
        assert not any(k.endswith("index.json") for k in keys) and "BUILD.json" not in keys
        assert [k for k in keys if k.startswith(".locks/")] == [later.key(later.generation)]  # nothing left of ours
    finally:
        later.release()
    monkeypatch.undo()
    point_at(monkeypatch, endpoint, str(tmp_path / "local-cache"))
    r = build(small_catalog, s3.url())  # the lock released: the rerun finishes
    assert r.failures == [] and r.indices_written


def test_dask_workers_check_the_lock_on_a_bucket(endpoint, monkeypatch, tmp_path):
    """The tasks run in a Dask worker process: after the takeover (done by the driver, right after the first task's
    result arrived), the worker refuses to publish — deterministically so for the fifth task, which is submitted
    only then (one worker keeps four in flight) — and the driver stops the build on the task's report."""
    from lyftprep.cache.objlock import ObjectLock
    from lyftprep.cache.remote import RemoteCacheFS
    from lyftprep.pipeline import runner
    from tests.pipeline.conftest import write_catalog, write_small_store

    store = write_small_store(tmp_path / "data" / "scenes.zarr", n_scenes=5, n_frames=20)
    catalog = write_catalog(tmp_path / "catalog.yaml", {"toy": {"store": str(store)}}, ["none"])
    point_at(monkeypatch, endpoint, str(tmp_path / "local-cache"))
    monkeypatch.setenv("LYFTPREP_LOCK_TTL_S", "600")
    s3 = S3(endpoint, new_bucket(endpoint))
    later = ObjectLock(RemoteCacheFS(s3.url()), clock=an_hour_ahead)
    snapshot: dict = {}
    refused: list[dict] = []  # the workers' reports of a publish refused
    real = runner._Recorder.__call__

    def on_result(self, job, result):
        refused.extend(f for f in result.failures if f["error"] == "LockLost")
        real(self, job, result)  # raises once a task reported the lock lost
        if later.generation is None:  # the first result: take the lock over
            later.acquire(log=lambda *_: None, wait=False)
            snapshot.update(bucket_state(s3))

    monkeypatch.setattr(runner._Recorder, "__call__", on_result)
    try:
        with pytest.raises(LockLost, match=r"lost the cache lock of s3://"):
            run_build(load_catalog(catalog, cache=s3.url()), workers=1, progress=False, log=lambda *_: None)
        assert refused and all("lost the cache lock" in f["message"] for f in refused)
        assert bucket_state(s3) == snapshot  # nothing published after the takeover, by the workers or the driver
        assert not any(k.endswith("index.json") for k in s3.keys())
    finally:
        later.release()
