"""Prefetch of a remote cache's shards in the order a sampler will read them.

A cold epoch from an object store is bounded by the network only if the next shards arrive while the current
ones are read. :class:`PrefetchSampler` wraps any sampler (``EpochSampler`` included; ``ShardLoader`` and a
torch ``DataLoader`` iterate it in the main process): when an iteration starts it takes the epoch's order and
starts a background thread that fetches the shard files of the upcoming samples into the machine's local
cache, in the order they are first needed, ``threads`` at a time (a store's latency is per request). It stays
at most ``ahead`` files ahead of the readers (fetching or fetched and not yet opened): a fetched file counts
as used once any process on the machine has opened it (opening marks a local copy used, see
:mod:`lyftprep.cache.mirror`), so the bound holds whichever loader and however many worker processes read.
Readers never wait for the thread: a shard it has not fetched yet is fetched by the reader that needs it (the
per-file lock makes the two share one download), and a thread fallen behind the readers skips the shards they
have passed instead of fetching again what they used and the cache dropped. On a local cache it is a plain pass-through.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

POLL_S = 0.05
BACKDATE_S = 0.05
LOOK = 8  # shards after the next one whose opens tell that the readers have passed it
FORGET_S = 30.0  # a fetched shard nobody opened for this long no longer holds a place in the window


class PrefetchSampler:
    """``sampler`` (its indices are positions of ``dataset``) with the shards of its order prefetched.

    ``dataset``: a :class:`~lyftprep.torch.ShardDataset` (or anything with ``source``, ``noise`` and
    ``sample_ids``) of ``catalog``. Attributes the wrapped sampler has (``set_epoch``, ``state_dict``, …) pass
    through, so it drops in where the sampler was.
    """

    def __init__(self, sampler: Iterable[int], dataset, catalog, ahead: int = 4, threads: int = 4) -> None:
        self.sampler, self.ahead, self.threads = sampler, max(1, int(ahead)), max(1, int(threads))
        self._fetch = catalog.shard_fetch
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.fetched = 0  # shard files this process's thread fetched or found present (for tests, benchmarks)
        if self._fetch is None:
            return
        static, identity = catalog.shard_paths(dataset.source, dataset.noise)
        self._paths = [(a, b) for a, b in zip(static, identity)]
        self._shard_of = shards_of(dataset, catalog)

    def __getattr__(self, name: str):
        if name == "sampler":  # not set yet (a copy being made): no recursion
            raise AttributeError(name)
        return getattr(self.sampler, name)

    def __len__(self) -> int:
        return len(self.sampler)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[int]:
        if self._fetch is None:
            yield from self.sampler
            return
        order = np.fromiter(iter(self.sampler), dtype=np.int64)
        self.stop()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(self.first_needed(order), self._stop), name="lyftprep-prefetch", daemon=True
        )
        self._thread.start()
        for i in order:
            yield int(i)

    def first_needed(self, order: np.ndarray) -> list[int]:
        """The shards of ``order`` (dataset positions), each once, in the order they are first needed."""
        shards = self._shard_of[order] if order.size else np.zeros(0, dtype=np.int64)
        _, first = np.unique(shards, return_index=True)
        return [int(shards[k]) for k in np.sort(first)]

    def _run(self, shards: list[int], stop: threading.Event) -> None:
        waiting: deque[tuple[str, float]] = deque()  # (path, mtime when fetched): fetched, not yet opened
        inflight: list[tuple[str, Future]] = []
        start = time.time()
        with ThreadPoolExecutor(self.threads, thread_name_prefix="lyftprep-prefetch") as pool:
            for i, shard in enumerate(shards):
                if self._passed(shards, i, start):
                    continue
                for path in self._paths[shard]:
                    while not stop.is_set():
                        self._settle(inflight, waiting)
                        _drop_used(waiting)
                        if len(waiting) + len(inflight) < self.ahead:
                            break
                        stop.wait(POLL_S)
                    if stop.is_set():
                        return
                    try:
                        inflight.append((path, pool.submit(self._fetch_one, path)))
                    except RuntimeError:  # the interpreter is exiting (no new futures): nothing left to prefetch for
                        return
            while inflight and not stop.is_set():
                stop.wait(POLL_S)
                self._settle(inflight, waiting)

    def _fetch_one(self, path: str) -> float | None:
        """Fetch one file; the mtime it was left with (None: failed; the reader that needs it fetches it and
        reports what is wrong)."""
        try:
            self._fetch(path)
            # backdated by a little more than a file-time tick (coarse on Linux): a later open moves it; by no more,
            # or the local cache's LRU would take it for the oldest file and evict it before its use
            fetched = time.time() - BACKDATE_S
            os.utime(path, (fetched, fetched))
            return fetched
        except Exception:
            return None

    def _settle(self, inflight: list[tuple[str, Future]], waiting: deque[tuple[str, float]]) -> None:
        """Move finished fetches from ``inflight`` to ``waiting``."""
        keep = []
        for path, future in inflight:
            if not future.done():
                keep.append((path, future))
            elif future.result() is not None:
                waiting.append((path, future.result()))
                self.fetched += 1
        inflight[:] = keep

    def _passed(self, shards: list[int], i: int, start: float) -> bool:
        """Whether the readers are past shard ``shards[i]``: it is not local while one of the next :data:`LOOK`
        was opened during this pass (a prefetch fallen behind would fetch again what they used and dropped)."""
        if _mtime(self._paths[shards[i]][0]) is not None:
            return False
        return any((_mtime(self._paths[s][0]) or 0.0) >= start for s in shards[i + 1 : i + 1 + LOOK])

    def stop(self) -> None:
        """Stop the prefetch thread (at the next file)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None


def shards_of(dataset, catalog) -> np.ndarray:
    """The ``shard_index`` of each position of ``dataset`` (its sample ids against the shards' first ids)."""
    shards = catalog.source_index(dataset.source).shards
    bases = np.array([s["sample_base"] for s in shards], dtype=np.int64)
    return np.searchsorted(bases, np.asarray(dataset.sample_ids, dtype=np.int64), side="right") - 1


SIZE_SAMPLE = 8  # shards whose read files are sized exactly (HEAD requests) to scale the index's shard bytes


def read_bytes_per_shard(dataset, catalog) -> np.ndarray:
    """Bytes of the files a reader of ``dataset`` fetches, per shard it reads (by ``shard_index`` order of
    ``np.unique(shards_of(...))``): the index records each shard's identity-free bytes (all of its files); the
    features and the setting's identity part of the :data:`SIZE_SAMPLE` largest shards, sized in the store,
    scale them (the largest ratio, so the estimate errs high)."""
    shards = catalog.source_index(dataset.source).shards
    used = np.unique(shards_of(dataset, catalog))
    recorded = np.array([float(shards[int(k)]["bytes"]) for k in used])
    static, identity = catalog.shard_paths(dataset.source, dataset.noise)
    folder = catalog.fs.mirror.folder(catalog.fs.root)
    ratio = 0.0
    for j in np.argsort(recorded)[-SIZE_SAMPLE:]:
        k = int(used[j])
        sizes = [catalog.fs.size(os.path.relpath(p, folder).replace(os.sep, "/")) for p in (static[k], identity[k])]
        if None in sizes or recorded[j] <= 0:
            ratio = max(ratio, 1.1)  # not sized: the identity part is ~5-10 % beside the recorded bytes
        else:
            ratio = max(ratio, sum(sizes) / recorded[j])
    return recorded * ratio


def shard_window(dataset, catalog, ahead: int = 4) -> int | None:
    """The most shards a ``shard_blocks`` block may hold so that two blocks (the one read and the one before it,
    which batches in flight may still read), the ``ahead`` files a :class:`PrefetchSampler` fetches beyond them
    and the download in flight fit the local cache's bound (less the indices and map rasters it keeps). None:
    every shard of ``dataset`` fits (no window is needed), or the
    cache is local. A CacheError when not even one shard fits beside the prefetched ones."""
    from lyftprep.cache.layout import is_shard_part
    from lyftprep.cache.mirror import TMP
    from lyftprep.errors import CacheError

    mirror = getattr(catalog.fs, "mirror", None)
    if catalog.shard_fetch is None or mirror is None:
        return None
    sizes = read_bytes_per_shard(dataset, catalog)
    if sizes.size == 0:
        return None
    kept = sum(e.size for e, rel in mirror.entries() if not is_shard_part(rel) and TMP not in e.path)
    room = mirror.max_bytes - kept  # a fetch evicts just the room it needs (LocalMirror.reserve)
    if sizes.sum() <= room:
        return None
    largest = float(sizes.max())
    extra = -(-max(1, int(ahead)) // 2) + 1  # ahead counts files (two per shard), and one download in flight
    # half of what fits: the previous block's shards stay while the loader's batches in flight finish them (LRU
    # evicts the block before it), so no reader loses a shard it still needs
    window = (int(room // largest) - extra) // 2
    if window < 1:
        raise CacheError(
            f"local cache '{mirror.directory}'",
            f"its bound ({mirror.max_bytes:,} bytes, {kept:,} of them indices and map rasters) holds fewer than "
            f"{2 + extra} shards of up to {int(largest):,} bytes: raise LYFTPREP_LOCAL_CACHE_BYTES",
        )
    return window


def _mtime(path: str) -> float | None:
    try:
        return os.stat(path).st_mtime
    except FileNotFoundError:
        return None


def _drop_used(waiting: deque[tuple[str, float]]) -> None:
    """Forget the fetched files some reader has opened since (their mtime moved), that were evicted, or that
    nobody opened for :data:`FORGET_S` (a touch lost to a race must not stall the window)."""
    keep = deque()
    now = time.time()
    while waiting:
        path, fetched = waiting.popleft()
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_mtime <= fetched and now - fetched < FORGET_S:
                keep.append((path, fetched))
    waiting.extend(keep)
