"""Prefetch of a remote cache's shards in the order a sampler will read them.

A cold epoch from an object store is bounded by the network only if the next shards arrive while the current
ones are read. :class:`PrefetchSampler` wraps any sampler (``EpochSampler`` included; ``ShardLoader`` and a
torch ``DataLoader`` iterate it in the main process, drawing indices as they hand batches to their workers):
when an iteration starts it takes the epoch's order and starts a background thread that fetches the shard files
of the upcoming samples into the machine's local cache, in the order they are first needed, ``threads`` at a
time (a store's latency is per request). Where the readers are is where the iteration is (the position of the
last index drawn: the loader's batches in flight are behind it by a few batches), so the thread never guesses
it: a shard whose samples have all been drawn is never fetched by it (its readers have it, or fetch it
themselves), one being drawn now is fetched at once, and the shards not yet reached hold at most ``ahead`` files
(what the local cache's bound must leave room for beside the shards being read: :func:`shard_window`). Readers
never wait for the thread: a shard it has not fetched yet is fetched by the reader that needs it (the per-file
lock makes the two share one download). On a local cache it is a plain pass-through.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait

import numpy as np

MANIFESTS_AHEAD = 16  # shards past the next one whose manifests are read ahead (a fetch then takes one request)
POLL_S = 0.01  # how often the thread looks at the iteration's position while it waits for it
DEFAULT_AHEAD = 4  # files
DEFAULT_THREADS = 4


class PrefetchSampler:
    """``sampler`` (its indices are positions of ``dataset``) with the shards of its order prefetched.

    ``dataset``: a :class:`~lyftprep.torch.ShardDataset` (or anything with ``source``, ``noise`` and
    ``sample_ids``) of ``catalog``. Attributes the wrapped sampler has (``set_epoch``, ``state_dict``, …) pass
    through, so it drops in where the sampler was.
    """

    def __init__(self, sampler: Iterable[int], dataset, catalog, ahead: int = DEFAULT_AHEAD,
                 threads: int = DEFAULT_THREADS) -> None:  # fmt: skip
        self.sampler, self.ahead, self.threads = sampler, max(1, int(ahead)), max(1, int(threads))
        self._fetch = catalog.shard_fetch
        self._learn = getattr(catalog.fs, "learn_reader_path", None)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pos = 0  # indices of the current pass drawn so far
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
        self._pos = 0
        self._thread = threading.Thread(
            target=self._run, args=(self.plan(order), self._stop), name="lyftprep-prefetch", daemon=True
        )
        self._thread.start()
        try:
            for k, i in enumerate(order.tolist()):
                self._pos = k + 1
                yield i
        finally:
            self._pos = order.size  # a pass ended or left early: nothing more is needed

    def first_needed(self, order: np.ndarray) -> list[int]:
        """The shards of ``order`` (dataset positions), each once, in the order they are first needed."""
        return [s for s, _, _ in self.plan(order)]

    def plan(self, order: np.ndarray) -> list[tuple[int, int, int]]:
        """(shard, first position, last position in ``order``) of each shard ``order`` reads, by first position."""
        if not order.size:
            return []
        shards = self._shard_of[order]
        uniq, first = np.unique(shards, return_index=True)
        _, last_rev = np.unique(shards[::-1], return_index=True)
        last = order.size - 1 - last_rev
        by_first = np.argsort(first, kind="stable")
        return [(int(uniq[k]), int(first[k]), int(last[k])) for k in by_first]

    def _run(self, plan: list[tuple[int, int, int]], stop: threading.Event) -> None:
        pool = ThreadPoolExecutor(self.threads, thread_name_prefix="lyftprep-prefetch")
        learn = None if self._learn is None else ThreadPoolExecutor(self.threads, thread_name_prefix="lyftprep-learn")
        try:
            inflight = self._schedule(plan, stop, pool, learn)
            while inflight and not stop.is_set():
                inflight = self._settle(inflight, stop)
        except RuntimeError:  # the interpreter is exiting (no new futures): nothing left to prefetch for
            return
        finally:
            for p in (pool, learn):  # a stopped pass's queued fetches are not needed
                if p is not None:
                    p.shutdown(wait=True, cancel_futures=True)

    def _schedule(self, plan: list[tuple[int, int, int]], stop: threading.Event, pool: ThreadPoolExecutor,
                  learn: ThreadPoolExecutor | None) -> set[Future]:  # fmt: skip
        """Submit the plan's files as the iteration's position allows (see the module doc), and the manifest reads
        of the :data:`MANIFESTS_AHEAD` shards after them (``learn``); the fetches running."""
        ahead: deque[tuple[int, int]] = deque()  # (first position, files) of shards submitted, not yet reached
        inflight: set[Future] = set()
        learned = 0
        for j, (shard, first, last) in enumerate(plan):
            if learn is not None:
                for s, _, _ in plan[max(learned, j + 1) : j + 1 + MANIFESTS_AHEAD]:
                    for path in self._paths[s]:
                        learn.submit(self._learn_one, path)
                learned = max(learned, j + 1 + MANIFESTS_AHEAD)
            files = self._paths[shard]
            while not stop.is_set():
                pos = self._pos
                while ahead and ahead[0][0] < pos:
                    ahead.popleft()
                if last < pos or first < pos or not ahead or sum(n for _, n in ahead) + len(files) <= self.ahead:
                    break
                inflight = self._settle(inflight, stop)
            if stop.is_set():
                break
            if last < self._pos:  # every sample of it drawn already: its readers have it or fetch it themselves
                continue
            inflight |= {pool.submit(self._fetch_one, path, last) for path in files}
            ahead.append((first, len(files)))
        return inflight

    def _settle(self, inflight: set[Future], stop: threading.Event) -> set[Future]:
        """Wait a little (for a fetch to end, or the position to move); the fetches still running."""
        if inflight:
            done, running = wait(inflight, timeout=POLL_S, return_when=FIRST_COMPLETED)
            self.fetched += sum(1 for f in done if f.result())
            return running
        stop.wait(POLL_S)
        return inflight

    def _learn_one(self, path: str) -> None:
        with contextlib.suppress(Exception):  # a missing manifest: the fetch reports it, naming the file
            self._learn(path)

    def _fetch_one(self, path: str, last: int) -> bool:
        """Fetch one file, unless the iteration has drawn every sample of its shard while it queued; False when
        skipped or failed (the reader that needs it fetches it and reports what is wrong)."""
        if last < self._pos:
            return False
        try:
            self._fetch(path)
            return True
        except Exception:
            return False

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
