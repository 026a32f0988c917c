"""Running shard jobs: in-process, on an embedded LocalCluster, or on an existing Dask cluster (``--scheduler``).

One task per shard; a task writes its outputs itself and returns a small :class:`ShardResult`. The driver keeps
at most ``window`` tasks in flight (a few per worker), so neither the driver's futures nor the scheduler's task
state grows with the number of shards: 134,622 scenes are ~16,000 jobs, submitted as earlier ones finish.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

from lyftprep.pipeline.plan import ShardJob
from lyftprep.pipeline.stages import ShardResult, failure_record, run_shard

TASKS_PER_WORKER = 4  # in flight per worker: enough to hide the driver's round trips, few enough to bound memory
# The embedded cluster's housekeeping, which runs for the whole build: with Dask's defaults (a statistical profiler
# sampling each worker's stack every 10 ms, event-loop health ticks every 20 ms, system and memory monitors) an
# idle 2-worker cluster here spent 0.085 CPU-s per second, with these 0.027, and `lyftprep build`'s marginal CPU
# per frame fell ~7 % (benchmarks/bench_build.py, CLI path). The profiler and the monitors feed only a dashboard,
# which the embedded cluster does not start; memory limits are still checked twice a second.
EMBEDDED_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "500ms",
}


@contextlib.contextmanager
def dask_client(scheduler: str | None, n_jobs: int, workers: int | None = None) -> Iterator:
    """An existing cluster (``--scheduler``) or an embedded LocalCluster sized to the machine."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(
        {"distributed.scheduler.worker-saturation": "inf", "distributed.logging.distributed": "error"}
    ):
        if scheduler:
            client = Client(scheduler, timeout="20s")
            try:
                yield client
            finally:
                client.close()
            return
        n = max(1, min(workers or (os.cpu_count() or 1), max(n_jobs, 1)))
        with dask.config.set(EMBEDDED_CLUSTER_CONFIG):  # read by the scheduler and passed to workers at their start
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=40,
                host="127.0.0.1",
                env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
            )
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()


def _task_failure(job: ShardJob, exc: BaseException) -> ShardResult:
    """A task that failed even after retries (its worker died, say), as a failed result."""
    return ShardResult(shard=job.shard.key, source=job.source, failures=[failure_record(job, "task", exc)])


def run_jobs(
    jobs: list[ShardJob],
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    on_result: Callable[[ShardJob, ShardResult], None] | None = None,
    lock: Any = None,
) -> list[ShardResult]:
    """Run every job; ``workers=0`` runs them in this process (debugging, tests). Results in completion order.
    ``lock``: the build's lock token (``token.verify(fs)``), which each task checks before every publish."""
    if not jobs:
        return []
    results: list[ShardResult] = []

    def done(job: ShardJob, result: ShardResult) -> None:
        results.append(result)
        if on_result is not None:
            on_result(job, result)

    if workers == 0:
        for job in jobs:
            done(job, run_shard(job, lock))
        return results
    from distributed import as_completed
    from tqdm import tqdm

    with dask_client(scheduler, len(jobs), workers) as client:
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        window = max(n_workers * TASKS_PER_WORKER, 1)
        pending = iter(jobs)
        of_future = {}

        def submit(job: ShardJob):
            fut = client.submit(run_shard, job, lock, key=f"shard-{job.source}-{job.shard.key}", retries=2, pure=False)
            of_future[fut.key] = job
            return fut

        first = [submit(j) for _, j in zip(range(window), pending)]
        bar = tqdm(total=len(jobs), desc="shards", unit="shard", disable=not progress, file=sys.stderr)
        stream = as_completed(first)
        for fut in stream:
            job = of_future.pop(fut.key)
            try:
                result = fut.result()
            except Exception as exc:
                result = _task_failure(job, exc)
            fut.release()
            done(job, result)
            bar.update(1)
            nxt = next(pending, None)
            if nxt is not None:
                stream.add(submit(nxt))
        bar.close()
    return results
