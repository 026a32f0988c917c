"""Training epochs from a bucket bigger than the local cache's bound (issue 25), shared by
``tests/cache/test_bucket_epoch.py`` (fetch counts and the bound) and ``benchmarks/bench_bucket_epoch.py``
(timings): a catalog of many small shards built into moto's S3 API, read back through the counting (and
optionally delaying) proxy of :mod:`tests.cache.proxy` by ``ShardLoader`` workers, while a thread samples what
the local cache holds, in its listing and on disk (unlinked files that a reader still has open included)."""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from tests.cache.proxy import fetch_stats
from tests.pipeline.conftest import write_catalog, write_small_store

SOURCE, NOISE = "toy", "none"
READ_PARTS = ("features.zarr.zip", "identity.zarr.zip")  # the shard files a sample reads


def write_bucket_catalog(tmp: Path, scenes: int, frames: int = 20) -> Path:
    """A store of ``scenes`` small scenes, one shard each (``frames`` samples a scene, less the edges)."""
    store = write_small_store(tmp / "data" / "scenes.zarr", n_scenes=scenes, n_frames=frames)
    return write_catalog(tmp / "catalog.yaml", {SOURCE: {"store": str(store)}}, [NOISE])


def build_into(s3, catalog: Path, tmp: Path) -> None:
    """Build the catalog on local disk and upload the cache into the bucket (``s3.url()``): the objects a build
    into the bucket writes (a store source: the same bytes but BUILD.json's timings, as
    tests/pipeline/test_object_store.py checks), at a fraction of its time on a loaded machine."""
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    local = tmp / "built"
    report = run_build(load_catalog(catalog, cache=str(local)), workers=0, progress=False, log=lambda *_: None)
    if report.failures:
        raise RuntimeError(f"build failed: {report.failures}")
    upload(s3, local)


def upload(s3, local: Path) -> None:
    """Every file of the local cache ``local`` into the bucket's cache prefix (``s3.url()``), under its key."""
    import fsspec

    fs = fsspec.filesystem("s3", client_kwargs={"endpoint_url": s3.endpoint}, skip_instance_cache=True)
    files = sorted(p for p in local.rglob("*") if p.is_file() and p.name != ".lock")
    fs.put([str(p) for p in files], [f"{s3.bucket}/cache/{p.relative_to(local).as_posix()}" for p in files])


def through(catalog: Path, endpoint: str) -> Path:
    """The same catalog with its endpoint in ``storage_options`` (they travel to the loader's workers with the
    dataset, whatever environment their forkserver started with)."""
    doc = yaml.safe_load(catalog.read_text())
    doc["storage_options"] = {"client_kwargs": {"endpoint_url": endpoint}}
    out = catalog.with_name(f"through-{abs(hash(endpoint)) % 10**8}.yaml")
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def epoch_parts(s3) -> dict[str, int]:
    """Every shard file one epoch reads (key → bytes): each shard's features and its setting's identity part."""
    return {
        k: n for k, n in s3.sizes().items() if k.endswith(READ_PARTS) and ("/static/" in k or f"/noise/{NOISE}/" in k)
    }


class CacheUsage:
    """The most the local cache held while it ran: ``files`` (the bytes of its files, downloads in flight
    included; reservations are sparse and not counted) and ``disk`` (allocated blocks, plus those of files it
    unlinked that a process in ``pids`` still has open)."""

    def __init__(self, directory: str, pids: list[int], period_s: float = 0.005) -> None:
        self.directory, self.pids, self.period_s = os.path.abspath(directory), pids, period_s
        self.files = self.disk = self.listed_disk = self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def sample(self) -> None:
        files, blocks = 0, {}  # blocks by (device, inode): a file both listed and open counts once
        for dirpath, dirnames, names in os.walk(self.directory):
            dirnames[:] = [d for d in dirnames if d != ".locks"]
            for n in names:
                try:
                    st = os.stat(os.path.join(dirpath, n))
                except FileNotFoundError:
                    continue
                blocks[(st.st_dev, st.st_ino)] = st.st_blocks * 512
                if not n.endswith("-reserve"):
                    files += st.st_size
        listed = sum(blocks.values())
        for pid in self.pids:
            fds = f"/proc/{pid}/fd"
            try:
                names = os.listdir(fds)
            except OSError:
                continue
            for fd in names:
                try:
                    if os.readlink(f"{fds}/{fd}").startswith(self.directory):
                        st = os.stat(f"{fds}/{fd}")
                        blocks[(st.st_dev, st.st_ino)] = st.st_blocks * 512
                except OSError:
                    continue
        self.files, self.disk = max(self.files, files), max(self.disk, sum(blocks.values()))
        self.listed_disk = max(self.listed_disk, listed)
        self.samples += 1

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def __enter__(self) -> CacheUsage:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(30)


@dataclass
class Epoch:
    seconds: float
    samples: int
    shard_bytes: int  # GET body bytes of shard files
    shard_gets: int
    shards_fetched: int  # distinct shard files
    requests: int
    cpu: dict[str, float] = field(default_factory=dict)  # CPU seconds of the epoch: "main", "workers", and others


@dataclass
class Run:
    order: str
    window: int | None
    bound: int
    per_epoch: int  # samples an epoch yields
    epochs: list[Epoch] = field(default_factory=list)
    max_files: int = 0
    max_disk: int = 0
    max_listed_disk: int = 0  # allocated blocks of the files it lists (no evicted file still open)
    usage_samples: int = 0


def run_epochs(catalog: Path, url: str, proxy: str, local_cache: str, bound: int, order: str = "auto",
               epochs: int = 2, batch_size: int = 4, workers: int = 2, seed: int = 0,
               prefetch: bool = True, max_samples: int | None = None,
               cpu_of: dict[str, int] | None = None) -> Run:  # fmt: skip
    """``epochs`` shuffled epochs of ``ShardDataset.epoch_sampler(order=order)`` through a ``ShardLoader`` of
    ``workers`` processes (started and set up before any clock), from a local cache at ``local_cache`` of ``bound``
    bytes; ``prefetch=False``: the same order without its prefetch thread (every shard fetched by the reader);
    ``cpu_of``: other processes (name → pid: the store, the proxy) whose CPU time each epoch records beside this
    process's and the workers'."""
    import psutil

    from lyftprep.catalog import Catalog
    from lyftprep.torch import ShardDataset
    from lyftprep.torch.loader import ShardLoader

    cat = Catalog.open(catalog, cache=url, local_cache=local_cache, local_cache_bytes=bound)
    ds = ShardDataset(cat, source=SOURCE, noise=NOISE, inputs="trackfree")
    sampler = ds.epoch_sampler(batch_size, seed=seed, order=order)
    if not prefetch:
        sampler = getattr(sampler, "sampler", sampler)
    run = Run(sampler.order, sampler.window, bound, sampler.per_rank)
    with ShardLoader(ds, batch_size, sampler=sampler, workers=workers) as loader:
        if not loader.wait_ready():
            raise RuntimeError("the loader's workers did not start")
        usage = CacheUsage(local_cache, [p.pid for p in loader._procs] + [os.getpid()])
        procs = {"main": [psutil.Process()], "workers": [psutil.Process(p.pid) for p in loader._procs]}
        procs |= {name: [psutil.Process(pid)] for name, pid in (cpu_of or {}).items()}

        def cpu() -> dict[str, float]:
            return {name: sum(sum(p.cpu_times()[:2]) for p in ps) for name, ps in procs.items()}

        fetch_stats(proxy, reset=True)
        with usage:
            for e in range(epochs):
                sampler.set_epoch(e)
                c0 = cpu()
                t0, n = time.perf_counter(), 0
                for batch in loader:
                    n += int(batch["sample_id"].shape[0])
                    if max_samples is not None and n >= max_samples:
                        break
                seconds = time.perf_counter() - t0
                used = {k: v - c0[k] for k, v in cpu().items()}
                if hasattr(sampler, "stop"):
                    sampler.stop()
                stats = fetch_stats(proxy, reset=True)
                shard = {k: v for k, v in stats["gets"].items() if k.endswith(READ_PARTS)}
                got, gets = sum(v[1] for v in shard.values()), sum(v[0] for v in shard.values())
                run.epochs.append(Epoch(seconds, n, got, gets, len(shard), stats["requests"], used))
        usage.sample()
    run.max_files, run.max_disk, run.usage_samples = usage.files, usage.disk, usage.samples
    run.max_listed_disk = usage.listed_disk
    return run
