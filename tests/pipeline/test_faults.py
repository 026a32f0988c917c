"""Fault injection: SIGKILL at named points and at random moments, a full disk, two builds at once.

Each ends with a rerun whose shards are byte-identical to a clean build and a passing ``verify``.
"""

from __future__ import annotations

import random
import signal
import subprocess
from pathlib import Path

import pytest

from lyftprep.cache.folder import MANIFEST
from lyftprep.catalog import Catalog
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from tests.pipeline.builds import build_command, build_env, kill_at, kill_group, watched_builds
from tests.pipeline.test_build import cache_digest

# Where a killed build can stop, stage by stage in the order a resumed build still reaches them: the shard stages
# run in Dask workers (the first time each worker process gets there), the index in the driver once all are in.
KILL_ROUNDS = [
    ["tracks.before-manifest", "static.mid-write", "static.before-publish", "between-stages"],
    ["static.mid-write", "static.before-publish"],  # the shard paused in round 1 has not published its static
    ["index.mid-write"],
]


def _cli_build(catalog: Path, cache: Path, fault: str | None = None, workers: int = 0, wait: bool = True):
    """The CLI build in its own session; with ``wait`` its (return code, output), its session killed whatever
    happens (a timeout included)."""
    proc = subprocess.Popen(
        build_command(catalog, cache, workers), env=build_env(fault), start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    if not wait:
        return proc
    try:
        out, _ = proc.communicate(timeout=240)
    finally:
        kill_group(proc)
    return proc.returncode, out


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
    """Three kills of a build on two Dask workers, each while one worker stands at a stage picked at random
    (the other worker is wherever its own task has got to): every round is killed mid-build, at that stage."""
    cache = tmp_path / "random"
    rng = random.Random(1234)
    with watched_builds() as builds:
        for i, points in enumerate(KILL_ROUNDS):
            point = rng.choice(points)
            assert kill_at(builds, f"round {i}", small_catalog, cache, point, workers=2) == f"{point}:1"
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
    """Build a holds the lock, paused in its first shard; b is started then and must wait; a goes on."""
    cache = tmp_path / "shared"
    with watched_builds() as builds:
        a = builds.start("a", small_catalog, cache, workers=1, fault="pause:static.before-publish")
        paused = builds.pause_of(a)
        b = builds.start("b", small_catalog, cache, workers=1)
        builds.line_of(b, "waiting for the cache lock")
        paused.conn.sendall(b"g")
        assert builds.exit_of(a) == 0 and builds.exit_of(b) == 0, (a.output, b.output)
        assert "nothing to do" in b.output, b.output  # b ran after a, on a's complete cache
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
