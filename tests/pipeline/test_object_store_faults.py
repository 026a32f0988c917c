"""Builds into a bucket (moto's server on loopback) killed at named points and at random moments, two at once,
and with credentials from the catalog: each rerun ends equal to a clean build, and ``verify`` passes."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lyftprep.catalog import Catalog
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from tests.cache.s3 import DUMMY_ENV, S3, digest, moto_server, new_bucket, point_at
from tests.pipeline.builds import kill_at, watched_builds
from tests.pipeline.test_build import cache_digest
from tests.pipeline.test_faults import KILL_ROUNDS, _cli_build  # the CLI in its own session (killed at the end)

LYFTPREP = [sys.executable, "-m", "lyftprep"]


@pytest.fixture(scope="module")
def endpoint():
    pytest.importorskip("moto.server")
    with moto_server() as url:
        yield url


@pytest.fixture
def s3(endpoint, monkeypatch, tmp_path) -> S3:
    """A fresh bucket, s3fs pointed at the server through the environment, a local cache under ``tmp_path``."""
    point_at(monkeypatch, endpoint, str(tmp_path / "local-cache"))
    # a killed build's lock is taken over 6 s later; a live one is renewed every 2 s: a loaded CI machine that
    # stalls a heartbeat for a second or two does not lose it
    monkeypatch.setenv("LYFTPREP_LOCK_TTL_S", "6")
    return S3(endpoint, new_bucket(endpoint))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A small catalog and the digest of its clean local build (what every bucket must end equal to)."""
    from tests.pipeline.conftest import write_catalog, write_small_store

    tmp = tmp_path_factory.mktemp("objfaults")
    store = write_small_store(tmp / "data" / "scenes.zarr", n_scenes=2)
    catalog = write_catalog(tmp / "catalog.yaml", {"toy": {"store": str(store)}}, ["none", "idswitch-p0.5-N"])
    r = run_build(load_catalog(catalog, cache=str(tmp / "clean")), workers=0, progress=False, log=lambda *_: None)
    assert r.failures == []
    return catalog, cache_digest(tmp / "clean")


def _assert_recovered(catalog: Path, s3, expect: dict, again: bool = False) -> str:
    rc, out = _cli_build(catalog, s3.url())
    assert rc == 0, out
    assert digest(s3.objects()) == expect
    report = verify_catalog(Catalog.open(catalog, cache=s3.url()))
    assert report.faults == [] and report.not_built == []
    if again:
        rc, again_out = _cli_build(catalog, s3.url())
        assert rc == 0 and "nothing to do" in again_out, again_out
    return out


def _nothing_complete_looking_is_partial(catalog: Path, s3) -> None:
    """Every manifest in the bucket verifies against its objects: a kill never leaves a manifest ahead of them."""
    from lyftprep.cache.manifest import verify_manifest
    from lyftprep.cache.storage import open_cache_fs

    fs = open_cache_fs(s3.url())
    for key in s3.keys():
        if key.startswith("sources/") and key.endswith(".json"):
            assert verify_manifest(fs, key) == [], key


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["kill:static.before-publish:2", "kill:index.mid-write"])
def test_sigkill_at_a_point_then_rerun(clean, s3, fault):
    catalog, expect = clean
    rc, out = _cli_build(catalog, s3.url(), fault=fault)
    assert rc == -signal.SIGKILL, out
    _nothing_complete_looking_is_partial(catalog, s3)
    out = _assert_recovered(catalog, s3, expect)
    assert "took over the cache lock of pid" in out  # the dead build's lock, once it expired


@pytest.mark.slow
def test_sigkill_at_random_moments_with_dask_workers(clean, s3):
    """Kills while one of two Dask workers stands at a stage picked at random, each mid-build (see test_faults)."""
    catalog, expect = clean
    rng = random.Random(1313)
    with watched_builds() as builds:
        for i, points in enumerate(KILL_ROUNDS[:2]):
            point = rng.choice(points)
            assert kill_at(builds, f"round {i}", catalog, s3.url(), point, workers=2) == f"{point}:1"
            _nothing_complete_looking_is_partial(catalog, s3)
    _assert_recovered(catalog, s3, expect, again=True)


@pytest.mark.slow
def test_two_concurrent_builds_on_one_bucket(clean, s3):
    """Build a holds the bucket's lock (renewed by its heartbeat) while paused in its first shard; b waits."""
    catalog, expect = clean
    with watched_builds() as builds:
        a = builds.start("a", catalog, s3.url(), fault="pause:static.before-publish")
        paused = builds.pause_of(a)
        b = builds.start("b", catalog, s3.url())
        builds.line_of(b, "waiting for the cache lock")
        paused.conn.sendall(b"g")
        assert builds.exit_of(a) == 0 and builds.exit_of(b) == 0, (a.output, b.output)
        assert "took over" not in a.output + b.output  # a's heartbeat kept the lock while it stood still
    assert digest(s3.objects()) == expect
    assert verify_catalog(Catalog.open(catalog, cache=s3.url())).faults == []


@pytest.mark.slow
def test_credentials_from_the_catalog_reach_the_workers_and_nothing_else(clean, s3, tmp_path, monkeypatch):
    """storage_options in catalog.yaml (no AWS_* variables at all), a build on a Dask worker process: the keys
    work and appear in no object, no local copy and no line of output."""
    catalog, expect = clean
    key_id, secret = "AKIACANARY0123456789", "canary-secret-9f8e7d6c5b4a"
    doc = yaml.safe_load(catalog.read_text())
    doc["storage_options"] = {
        "key": key_id,
        "secret": secret,
        "client_kwargs": {"endpoint_url": s3.endpoint, "region_name": DUMMY_ENV["AWS_DEFAULT_REGION"]},
    }
    with_keys = tmp_path / "catalog.yaml"
    with_keys.write_text(yaml.safe_dump(doc))
    for k in (*DUMMY_ENV, "AWS_ENDPOINT_URL"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    rc, out = _cli_build(with_keys, s3.url(), workers=1)
    assert rc == 0, out
    ls = subprocess.run(
        [*LYFTPREP, "catalog", "ls", "--catalog", str(with_keys), "--cache", s3.url(), "--local-cache",
         str(tmp_path / "lc")], capture_output=True, text=True, timeout=120, env={**os.environ},
    )  # fmt: skip
    assert ls.returncode == 0, ls.stderr
    objects = s3.objects()
    assert digest(objects) == expect
    local = b"".join(p.read_bytes() for p in (tmp_path / "lc").rglob("*") if p.is_file())
    for text in (out, ls.stdout, ls.stderr):
        assert key_id not in text and secret not in text
    for blob in (*objects.values(), local):
        assert key_id.encode() not in blob and secret.encode() not in blob
