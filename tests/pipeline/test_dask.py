"""The build on real Dask clusters: an external scheduler with two workers on loopback, and the embedded one."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from tests.pipeline.test_build import cache_digest

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def external_cluster(tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    common = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tmp_path, start_new_session=True)
    procs: list[subprocess.Popen] = []
    try:  # whatever fails below (a start, the wait, the test), every process started here is killed
        procs.append(
            subprocess.Popen(
                [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                **common,
            )
        )
        for i in range(2):
            worker = [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard"]
            worker += ["--name", f"w{i}", "--local-directory", str(tmp_path / f"w{i}")]
            procs.append(subprocess.Popen(worker, **common))
        _wait_for_workers(address, procs, n=2)
        yield address
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)  # its own children (a nanny's worker) too
            p.wait()


def _wait_for_workers(address: str, procs: list[subprocess.Popen], n: int) -> None:
    """Until the scheduler counts ``n`` workers; each try is a connection with its own timeout, not a guessed
    pause, and a process that died ends the wait at once."""
    from distributed import Client

    deadline = time.monotonic() + 120
    while True:
        dead = [p.args[1] for p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f"the external Dask cluster's {dead} exited before it came up")
        try:
            with Client(address, timeout="5s") as c:
                c.wait_for_workers(n, timeout=10)
                return
        except (OSError, TimeoutError):
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("the external Dask cluster did not come up")


@pytest.mark.slow
def test_external_scheduler_gives_byte_identical_shards(small_catalog, tmp_path, external_cluster):
    local = run_build(load_catalog(small_catalog), workers=0, progress=False, log=lambda *_: None)
    assert local.failures == []
    remote = run_build(
        load_catalog(small_catalog, cache=str(tmp_path / "remote")),
        scheduler=external_cluster,
        progress=False,
        log=lambda *_: None,
    )
    assert remote.failures == [] and remote.ran["static"] == 3
    assert cache_digest(tmp_path / "remote") == cache_digest(Path(small_catalog).parent / "cache")


@pytest.mark.slow
def test_embedded_cluster_one_and_two_workers_agree(small_catalog, tmp_path):
    one = run_build(
        load_catalog(small_catalog, cache=str(tmp_path / "one")), workers=1, progress=False, log=lambda *_: None
    )
    two = run_build(
        load_catalog(small_catalog, cache=str(tmp_path / "two")), workers=2, progress=False, log=lambda *_: None
    )
    assert one.failures == [] and two.failures == []
    assert cache_digest(tmp_path / "one") == cache_digest(tmp_path / "two")


def test_embedded_cluster_workers_skip_dashboard_housekeeping():
    """The embedded cluster's workers start with the profiler off and slow ticks (EMBEDDED_CLUSTER_CONFIG reaches
    the worker processes, not only the driver), and the driver's own config is left as it was."""
    import dask
    import distributed  # noqa: F401  (registers its config defaults)

    from lyftprep.pipeline.execute import EMBEDDED_CLUSTER_CONFIG, dask_client

    keys = sorted(EMBEDDED_CLUSTER_CONFIG)
    before = [dask.config.get(k) for k in keys]
    with dask_client(None, n_jobs=1, workers=1) as client:
        seen = client.run(lambda: [dask.config.get(k) for k in keys])
    assert list(seen.values()) == [[EMBEDDED_CLUSTER_CONFIG[k] for k in keys]]
    assert [dask.config.get(k) for k in keys] == before
