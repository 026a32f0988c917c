"""``ShardLoader``: batches from worker processes through a ring of preallocated shared-memory slots.

Why not ``torch.utils.data.DataLoader``: a study sample is big (~1 MB compact, 3.7 MB dense track-free, 25 MB
dense track-based) and a DataLoader worker hands every batch over in a fresh shared-memory segment (allocate,
fault every page in, copy, pass a descriptor, map, unmap). On this 2-core machine that caps a 512² track-free
batch stream at ~300-380 samples/s whatever the decode speed, and two workers are no faster than one. Here each
worker owns ``slots`` fixed buffers of one batch each, mapped once by both sides: a worker writes a batch's big
arrays (``image``, or the compact ``map``) straight into a free slot (the reader composes or warps into it),
and the rest travels by pickle (as numpy, by value): the per-agent arrays and the compact form's label blocks,
~150 kB a sample, whose number varies.

Batches stay valid as long as the caller holds them, as a DataLoader's do: a batch's big tensors view its slot,
and the slot goes back to its worker only when every tensor viewing it has been dropped (a finalizer on the
arrays under them). A loop that keeps a batch, or copies it to a device while the loader refills, reads what the
worker wrote. With ``slots`` per worker (default 4) a caller may hold a few batches (the loop's current one and
one in flight to the device) while the workers fill the rest. If a caller holds every slot of a worker, that
worker's next batch comes in fresh memory, pickled through the result queue like a DataLoader's (slower, never
a deadlock). ``copy=True`` clones the big tensors and returns the slot at once. ``pin_memory=True`` copies a
batch into page-locked memory from torch's pinned allocator, which tracks the streams of ``non_blocking``
copies (a slot itself is never pinned, so refilling it cannot race a DMA); it is a no-op where CUDA is not
available (the CPU-only build: nothing to pin for). ``map`` tensors are channels-last views, (B, 3, H, W) over
(B, H, W, 3) memory: the crop is warped straight into the slot, with no transposing copy.

Order is deterministic: batch ``k`` of a pass is built by worker ``k % workers``. The sampler is iterated in this
process, a batch at a time as batches are dispatched (a prefetching sampler sees where the readers are), so
``EpochSampler.set_epoch`` and a resumed position take effect at the next pass, exactly as with a DataLoader.
Workers start from a forkserver (:func:`lyftprep.torch.workers.worker_context`), set their thread pools
(:func:`lyftprep.torch.workers.worker_init`, ``worker_threads`` each) and persist until :meth:`close` (or garbage
collection).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import queue
import threading
import time
import traceback
import weakref
from collections import deque
from collections.abc import Iterable, Iterator
from multiprocessing import shared_memory

import numpy as np
import torch

from lyftprep.torch.dataset import collate

# How often a wait for a batch checks that the workers are alive (a liveness poll, not a synchronisation)
_LIVENESS_POLL_S = 1.0

SLOT_KEYS = ("image", "map")  # the large fixed-shape arrays that go through the slots
CHANNELS_LAST = ("map",)  # (3, H, W) per sample, stored (H, W, 3): the map crop's own layout


def _storage_shape(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """A sample's array shape as the slot stores it (channels last for the map)."""
    return (*shape[1:], shape[0]) if key in CHANNELS_LAST and len(shape) == 3 else shape


def _layout(arrays: dict[str, tuple[tuple[int, ...], str]], batch_size: int, slots: int) -> tuple[dict, int]:
    """key → (offset, per-sample shape, dtype str) inside one worker's block, and the block's bytes."""
    layout, offset = {}, 0
    for key in SLOT_KEYS:
        if key not in arrays:
            continue
        shape, dt = arrays[key]
        layout[key] = (offset, tuple(shape), np.dtype(dt).str)
        offset += slots * batch_size * int(np.prod(shape)) * np.dtype(dt).itemsize
        offset = -(-offset // 64) * 64
    return layout, max(offset, 64)


def _sample_arrays(dataset) -> dict[str, tuple[tuple[int, ...], str]]:
    """The slot keys' shapes and dtypes: from the dataset's buffer layout when it has one, else its first sample."""
    layout_of = getattr(dataset, "buffer_layout", None)
    if layout_of is not None:
        return {k: (tuple(s), np.dtype(d).str) for k, (s, d) in layout_of().items() if k in SLOT_KEYS}
    first = dataset[0]
    return {k: (tuple(first[k].shape), first[k].numpy().dtype.str) for k in SLOT_KEYS if k in first}


def _views(buf, layout: dict, batch_size: int, slots: int) -> dict[str, np.ndarray]:
    """Each key's (slots, batch, *storage shape) array over a worker's block."""
    return {
        key: np.ndarray((slots, batch_size, *_storage_shape(key, shape)), dtype=np.dtype(dt), buffer=buf, offset=off)
        for key, (off, shape, dt) in layout.items()
    }


def _sample_view(storage: np.ndarray, key: str) -> np.ndarray:
    """One sample's destination in a slot, in the sample's own shape (the map: channel-first over HWC)."""
    return storage.transpose(2, 0, 1) if key in CHANNELS_LAST and storage.ndim == 3 else storage


def _batch_tensor(storage: np.ndarray, key: str) -> torch.Tensor:
    t = torch.from_numpy(storage)
    return t.permute(0, 3, 1, 2) if key in CHANNELS_LAST and storage.ndim == 4 else t


# ---- the worker ------------------------------------------------------------------------------------------------
def _direct_keys(dataset, layout: dict) -> list[str]:
    """Slot keys the dataset can write straight into caller buffers (``get(i, buffers=...)``): all of them when
    the slots were laid out from its own ``buffer_layout`` (:func:`_sample_arrays`), none otherwise."""
    if not (hasattr(dataset, "buffer_layout") and hasattr(dataset, "get")):
        return []
    return list(layout)


def _fits(value: torch.Tensor, shape: tuple[int, ...], dt: str) -> bool:
    return tuple(value.shape) == shape and value.numpy().dtype.str == dt


def _in_slot(value: torch.Tensor, dst: np.ndarray) -> bool:
    """Whether the dataset wrote ``value`` straight into ``dst`` (its buffer)."""
    return value.data_ptr() == dst.__array_interface__["data"][0]


def _fill_batch(dataset, views: dict, layout: dict, direct: list[str], slot: int | None, indices) -> tuple:
    """Build one batch: big arrays into ``slot`` (None: every slot is held, all of it goes by value)."""
    samples = []
    for j, i in enumerate(int(k) for k in indices):
        if slot is not None and direct:
            bufs = {key: _sample_view(views[key][slot, j], key) for key in direct}
            samples.append(dataset.get(i, buffers=bufs))
        else:
            samples.append(dataset[i])
    in_slot = []
    if slot is not None:
        for key, (_off, shape, dt) in layout.items():
            if not all(key in s and _fits(s[key], shape, dt) for s in samples):
                continue  # a sample whose array is not the slot's shape or dtype: collated, by value
            for j, s in enumerate(samples):
                dst = _sample_view(views[key][slot, j], key)
                value = s.pop(key)
                if not _in_slot(value, dst):
                    dst[...] = value.numpy()
            in_slot.append(key)
    small = {k: v.numpy() for k, v in collate(samples).items()}  # by value: small arrays pickle fast
    return in_slot, small


def _worker_main(dataset, shm_name, layout, batch_size, slots, tasks, results, worker_id, threads, environ,
                 ready=None) -> None:  # fmt: skip
    from lyftprep.torch.workers import worker_init

    # The forkserver's environment is the one it started with (maybe long before this loader, e.g. before a
    # training script set its bucket credentials): take the loader's, so a worker reads what the loader would
    os.environ.clear()
    os.environ.update(environ)
    worker_init(worker_id, threads)
    connect = getattr(dataset, "connect", None)  # a remote cache's client, made before the worker says it is ready
    if callable(connect):
        with contextlib.suppress(Exception):  # a storage that cannot connect fails the fetch that needs it, named
            connect()
    shm = shared_memory.SharedMemory(name=shm_name)
    views = _views(shm.buf, layout, batch_size, slots)
    direct = _direct_keys(dataset, layout)
    if ready is not None:
        ready.set()
    try:
        while True:
            task = tasks.get()
            if task is None:
                break
            batch_no, slot, indices = task
            try:
                in_slot, small = _fill_batch(dataset, views, layout, direct, slot, indices)
                results.put((batch_no, worker_id, slot, len(indices), in_slot, small, None))
            except Exception:
                results.put((batch_no, worker_id, slot, len(indices), [], None, traceback.format_exc()))
    finally:
        del views
        shm.close()


def _cleanup(procs, task_queues, blocks) -> None:
    for q in task_queues:
        try:
            q.put(None)
        except (OSError, ValueError):
            pass
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()
            p.join(timeout=2)
    for shm in blocks:
        try:
            shm.unlink()  # first: the name goes even if a caller still holds a view of the memory
        except FileNotFoundError:
            pass
        try:
            shm.close()
        except BufferError:
            pass  # a caller still holds a batch; the mapping lives (and stays valid) until it is dropped


class _SlotLease:
    """A batch's hold on its slot: handed back (to ``released``) when the last of its arrays is collected.

    Finalizers may run in any thread that drops the last reference (a pin or device-copy thread, say), hence the
    lock; ``released`` is a deque (thread-safe appends) that the iterating thread drains."""

    __slots__ = ("_key", "_left", "_lock", "_released")

    def __init__(self, released: deque, worker: int, slot: int, arrays: int) -> None:
        self._released, self._key, self._left, self._lock = released, (worker, slot), arrays, threading.Lock()

    def drop(self) -> None:
        with self._lock:
            self._left -= 1
            done = self._left == 0
        if done:
            self._released.append(self._key)


class ShardLoader:
    """Iterate batches of ``dataset`` (``collate``'s dict) built by ``workers`` processes (see the module doc)."""

    def __init__(
        self,
        dataset,
        batch_size: int,
        sampler: Iterable[int] | None = None,
        workers: int = 2,
        slots: int = 4,
        drop_last: bool = False,
        copy: bool = False,
        pin_memory: bool = False,
        worker_threads: int = 1,
        timeout_s: float = 300.0,
    ) -> None:
        if workers < 1 or slots < 2 or batch_size < 1 or worker_threads < 1:
            raise ValueError(
                f"ShardLoader: workers={workers} (>= 1), slots={slots} (>= 2), batch_size={batch_size}, "
                f"worker_threads={worker_threads} (>= 1)"
            )
        self.dataset, self.batch_size, self.sampler = dataset, batch_size, sampler
        self.workers, self.slots, self.drop_last, self.copy, self.timeout_s = workers, slots, drop_last, copy, timeout_s
        self.worker_threads = worker_threads
        self.pin_memory = pin_memory and torch.cuda.is_available()  # nothing to pin for without CUDA
        self._procs: list = []
        self._tasks: list = []
        self._blocks: list[shared_memory.SharedMemory] = []
        self._views: list[dict[str, np.ndarray]] = []
        self._free: list[deque[int]] = []
        self._released: deque[tuple[int, int]] = deque()
        self._results = None
        self._finalizer = None
        self._ready: list = []

    def __len__(self) -> int:
        n = len(self.sampler) if self.sampler is not None else len(self.dataset)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    # ---- workers -------------------------------------------------------------------------------------------
    def _start(self) -> None:
        if self._procs:
            return
        from lyftprep.torch.workers import worker_context

        ctx = worker_context()
        layout, nbytes = _layout(_sample_arrays(self.dataset), self.batch_size, self.slots)
        self._layout = layout
        self._results = ctx.Queue()
        self._released = deque()  # a fresh one: leases of batches from before a close() return nothing here
        self._free = [deque(range(self.slots)) for _ in range(self.workers)]
        for w in range(self.workers):
            shm = shared_memory.SharedMemory(create=True, size=nbytes)
            self._blocks.append(shm)
            self._views.append(_views(shm.buf, layout, self.batch_size, self.slots))
            q = ctx.Queue()
            self._tasks.append(q)
            args = (self.dataset, shm.name, layout, self.batch_size, self.slots, q, self._results, w)
            ready = ctx.Event()
            self._ready.append(ready)
            p = ctx.Process(
                target=_worker_main, args=(*args, self.worker_threads, dict(os.environ), ready), daemon=True
            )
            p.start()
            self._procs.append(p)
        self._finalizer = weakref.finalize(self, _cleanup, list(self._procs), list(self._tasks), list(self._blocks))

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Start the workers and wait until each has imported and set up (what a first batch would otherwise
        include: seconds on a loaded machine); False when ``timeout_s`` (default: the loader's) ran out first."""
        self._start()
        timeout = self.timeout_s if timeout_s is None else timeout_s
        return all(r.wait(timeout) for r in self._ready)

    def close(self) -> None:
        """Stop the workers and free the shared memory (also done at garbage collection). Batches the caller
        still holds stay valid: their memory is unmapped when they are dropped."""
        self._views.clear()
        if self._finalizer is not None:
            self._finalizer()
        self._procs, self._tasks, self._blocks, self._finalizer, self._ready = [], [], [], None, []

    def __enter__(self) -> ShardLoader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def free_slots(self) -> list[int]:
        """Free slots per worker (slots of dropped batches included): for tests and diagnostics."""
        self._collect_released()
        return [len(f) for f in self._free]

    def _collect_released(self) -> None:
        while self._released:
            w, slot = self._released.popleft()
            self._free[w].append(slot)

    def _receive(self, pending: dict) -> None:
        """The next result; a worker that died (killed, out of memory, ``os._exit``) fails the pass at once.

        A dead worker never answers, so a plain ``get(timeout_s)`` waited the whole timeout (5 minutes by
        default) before saying so; the wait is cut into short polls that check the workers between them.
        """
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                item = self._results.get(timeout=min(_LIVENESS_POLL_S, max(deadline - time.monotonic(), 0.0)))
                break
            except queue.Empty:
                dead = {i: p.exitcode for i, p in enumerate(self._procs) if not p.is_alive()}
                if dead:
                    codes = ", ".join(f"worker {i} exit code {c}" for i, c in dead.items())
                    raise RuntimeError(
                        f"ShardLoader: {codes} (-9: killed, e.g. out of memory); its batches will never come"
                    ) from None
                if time.monotonic() >= deadline:
                    raise RuntimeError(f"ShardLoader: no batch for {self.timeout_s:.0f} s") from None
        pending[item[0]] = item

    # ---- iteration -----------------------------------------------------------------------------------------
    def _index_batches(self) -> _Batches:
        """The pass's batches, drawn from the sampler as they are dispatched (see :class:`_Batches`)."""
        indices = iter(range(len(self.dataset))) if self.sampler is None else iter(self.sampler)
        return _Batches(indices, self.batch_size, self.drop_last)

    def _dispatch(self, batches: _Batches, dispatched: int, wanted: int) -> int:
        """Send batches, in order, to workers with a free slot; the batch the caller waits for (``wanted``) goes
        without a slot when the caller holds every slot of its worker. Returns the new dispatch count."""
        self._collect_released()
        while not batches.done:
            w = dispatched % self.workers
            if self._free[w]:
                slot = self._free[w].popleft()
            elif dispatched == wanted:  # no batch of this worker is in flight: the caller holds all its slots
                slot = None
            else:
                break
            batch = batches.next()
            if batch is None:
                if slot is not None:
                    self._free[w].appendleft(slot)
                break
            self._tasks[w].put((dispatched, slot, batch))
            dispatched += 1
        return dispatched

    def _batch(self, item: tuple) -> dict:
        """The caller's batch: small arrays by value, big ones viewing the slot (held until they are dropped)."""
        batch_no, w, slot, count, in_slot, small, error = item
        if error is not None:
            self._give_back(w, slot)
            raise RuntimeError(f"ShardLoader worker {w} failed on batch {batch_no}:\n{error}")
        batch = {key: self._own(torch.from_numpy(v)) for key, v in small.items()}
        keep = bool(in_slot) and not (self.copy or self.pin_memory)
        lease = _SlotLease(self._released, w, slot, len(in_slot)) if keep else None
        for key in in_slot:
            storage = self._views[w][key][slot, :count]  # a fresh array object per batch: the lease watches it
            if lease is not None:
                weakref.finalize(storage, lease.drop)
                batch[key] = _batch_tensor(storage, key)
            else:
                batch[key] = self._own(_batch_tensor(storage, key), copy=True)
        if not keep:
            self._give_back(w, slot)
        return batch

    def _own(self, t: torch.Tensor, copy: bool = False) -> torch.Tensor:
        """``t`` in pinned memory (``pin_memory``), else a clone when it views a slot (``copy``), else itself."""
        if self.pin_memory:
            return t.pin_memory()
        return t.clone() if copy else t

    def _give_back(self, w: int, slot: int | None) -> None:
        if slot is not None:
            self._free[w].append(slot)

    def __iter__(self) -> Iterator[dict]:
        self._start()
        batches = self._index_batches()
        pending: dict[int, tuple] = {}
        dispatched = received = k = 0
        try:
            while True:
                dispatched = self._dispatch(batches, dispatched, k)
                if k >= dispatched:  # the sampler ran out
                    break
                while k not in pending:
                    self._receive(pending)
                received += 1
                yield self._batch(pending.pop(k))
                k += 1
        finally:
            batches.close()
            # a pass left early (break, error): collect what is still in flight so the next pass starts clean
            while received + len(pending) < dispatched and self._procs:
                try:
                    self._receive(pending)
                except RuntimeError:
                    break
            for item in pending.values():
                self._give_back(item[1], item[2])
            pending.clear()


class _Batches:
    """A pass's batches, drawn from the sampler's iterator one batch at a time as workers take them (an int64
    array each), not all at its start: a sampler that prefetches (:class:`~lyftprep.cache.prefetch.PrefetchSampler`)
    then knows where the readers are, as with a DataLoader, which also draws lazily."""

    def __init__(self, indices: Iterator[int], batch_size: int, drop_last: bool) -> None:
        self._indices, self.batch_size, self.drop_last = indices, batch_size, drop_last
        self.done = False

    def next(self) -> np.ndarray | None:
        """The next batch (None: none left; the last may be short unless ``drop_last``)."""
        if self.done:
            return None
        batch = np.fromiter(itertools.islice(self._indices, self.batch_size), dtype=np.int64)
        if batch.size < self.batch_size:
            self.done = True
            if batch.size == 0 or self.drop_last:
                return None
        return batch

    def close(self) -> None:
        """End the sampler's iteration (a pass left early: a prefetching sampler's thread then stops fetching)."""
        self.done = True
        close = getattr(self._indices, "close", None)
        if close is not None:
            close()
