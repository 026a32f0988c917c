"""Fault injection: SIGKILL at named points and at random moments, a full disk, two builds at once.

Each ends with a rerun whose shards are byte-identical to a clean build and a passing ``verify``.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lyftprep.cache.folder import MANIFEST
from lyftprep.catalog import Catalog
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from tests.pipeline.test_build import cache_digest

LYFTPREP = [sys.executable, "-m", "lyftprep"]


def _cli_build(catalog: Path, cache: Path, fault: str | None = None, workers: int = 0, wait: bool = True):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    env.pop("LYFTPREP_FAULT", None)
    if fault:
        env["LYFTPREP_FAULT"] = fault
    cmd = [
        *LYFTPREP,
        "build",
        "--catalog",
        str(catalog),
        "--cache",
        str(cache),
        "--workers",
        str(workers),
        "--no-progress",
    ]
    proc = subprocess.Popen(
        cmd, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    if wait:
        out, _ = proc.communicate(timeout=240)
        return proc.returncode, out
    return proc


@pytest.fixture
def clean_digest(small_catalog, tmp_path):
    r = run_build(
        load_catalog(small_catalog, cache=str(tmp_path / "clean")), workers=0, progress=False, log=lambda *_: None
    )
    assert r.failures == []
    return cache_digest(tmp_path / "clean")


def _assert_recovered(small_catalog, cache: Path, clean_digest) -> None:
    rc, out = _cli_build(small_catalog, cache)
    assert rc == 0, out
    assert cache_digest(cache) == clean_digest
    report = verify_catalog(Catalog.open(small_catalog, cache=str(cache)))
    assert report.faults == [] and report.not_built == []
    rc, out = _cli_build(small_catalog, cache)
    assert rc == 0 and "nothing to do" in out, out


def _no_complete_looking_partial(cache: Path) -> None:
    """Every folder with a manifest verifies; everything else is a staging leftover or has no manifest."""
    from lyftprep.cache.fs import LocalCacheFS
    from lyftprep.cache.manifest import verify_folder_output

    for manifest in cache.rglob(MANIFEST):
        folder = manifest.parent
        if any(part.startswith((".staging-", ".retired-")) for part in folder.parts):
            continue
        assert verify_folder_output(LocalCacheFS(str(folder.parent)), folder.name) == [], folder


@pytest.mark.slow
@pytest.mark.parametrize(
    "fault",
    [
        "kill:static.mid-write",  # during a shard write
        "kill:static.before-publish:2",  # second shard staged and complete but not yet in place
        "kill:tracks.before-manifest:4",
        "kill:between-stages:5",
        "kill:index.mid-write",  # during index writing
    ],
)
def test_sigkill_at_a_point_then_rerun(small_catalog, tmp_path, clean_digest, fault):
    cache = tmp_path / "killed"
    rc, out = _cli_build(small_catalog, cache, fault=fault)
    assert rc == -signal.SIGKILL, out
    _no_complete_looking_partial(cache)
    _assert_recovered(small_catalog, cache, clean_digest)


@pytest.mark.slow
def test_sigkill_at_random_moments_with_dask_workers(small_catalog, tmp_path, clean_digest):
    cache = tmp_path / "random"
    rng = random.Random(1234)
    for _ in range(3):
        proc = _cli_build(small_catalog, cache, workers=2, wait=False)
        time.sleep(rng.uniform(1.0, 4.0))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
        _no_complete_looking_partial(cache)
    _assert_recovered(small_catalog, cache, clean_digest)


def test_disk_full_fails_cleanly_and_rerun_finishes(small_catalog, tmp_path, clean_digest):
    cache = tmp_path / "full"
    rc, out = _cli_build(small_catalog, cache, fault="enospc:static.mid-write:2")
    assert rc == 1, out
    assert "No space left on device" in out and "ledger" in out
    ledger = (cache / "ledger.jsonl").read_text()
    assert "OSError" in ledger and "static" in ledger
    assert not (cache / "sources" / "toy" / "index" / MANIFEST).exists()  # no index over a partial build
    _no_complete_looking_partial(cache)
    _assert_recovered(small_catalog, cache, clean_digest)


@pytest.mark.slow
def test_two_concurrent_builds_on_one_cache(small_catalog, tmp_path, clean_digest):
    cache = tmp_path / "shared"
    a = _cli_build(small_catalog, cache, workers=1, wait=False)
    b = _cli_build(small_catalog, cache, workers=1, wait=False)
    out_a, _ = a.communicate(timeout=240)
    out_b, _ = b.communicate(timeout=240)
    assert a.returncode == 0 and b.returncode == 0, (out_a, out_b)
    assert "waiting for the cache lock" in out_a + out_b
    assert cache_digest(cache) == clean_digest
    report = verify_catalog(Catalog.open(small_catalog, cache=str(cache)))
    assert report.faults == [] and report.not_built == []


@pytest.mark.slow
def test_a_dask_worker_killed_mid_task(small_catalog, tmp_path, clean_digest, monkeypatch):
    """The worker running a shard dies during its write; Dask reruns the task elsewhere and the build completes."""
    marker = tmp_path / "worker-killed"
    monkeypatch.setenv("LYFTPREP_FAULT", "killworker:static.mid-write")
    monkeypatch.setenv("LYFTPREP_FAULT_MARKER", str(marker))
    cache = tmp_path / "workerkill"
    report = run_build(load_catalog(small_catalog, cache=str(cache)), workers=2, progress=False, log=lambda *_: None)
    assert marker.exists(), "the fault point was never reached"
    assert report.failures == []
    monkeypatch.delenv("LYFTPREP_FAULT")
    assert cache_digest(cache) == clean_digest
    report = verify_catalog(Catalog.open(small_catalog, cache=str(cache)))
    assert report.faults == [] and report.not_built == []
