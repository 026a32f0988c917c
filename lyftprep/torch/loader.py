"""``ShardLoader``: batches from worker processes through a ring of preallocated shared-memory slots.

Why not ``torch.utils.data.DataLoader``: a study sample is big (3.7 MB for the track-free image, 25 MB for the
dense track-based one) and a DataLoader worker hands every batch over in a fresh shared-memory segment (allocate,
fault every page in, copy, pass a descriptor, map, unmap). On this 2-core machine that caps a 512² track-free
batch stream at ~300-380 samples/s whatever the decode speed, and two workers are no faster than one. Here each
worker owns ``slots`` fixed buffers of one batch each, mapped once by both sides: a worker writes a batch's big
arrays (``image``, ``map``, ``labels``) straight into a free slot, and only the small per-agent arrays travel by
pickle (as numpy, by value). The cap rises to ~1500 samples/s (one memcpy per sample).

Contract: the big tensors of a batch are views of a slot, valid until the next batch is requested (the slot is then
handed back to its worker). A training step (forward, backward, or ``.to(device)``) is done by then; pass
``copy=True`` to keep batches longer. Order is deterministic: batch ``k`` of a pass is built by worker
``k % workers``. The sampler is iterated in this process, so ``EpochSampler.set_epoch`` and a resumed position
take effect at the next pass, exactly as with a DataLoader. Workers start from a forkserver
(:func:`lyftprep.torch.train.worker_context`) and persist until :meth:`close` (or garbage collection).
"""

from __future__ import annotations

import queue
import traceback
import weakref
from collections import deque
from collections.abc import Iterable, Iterator
from multiprocessing import shared_memory

import numpy as np
import torch

from lyftprep.torch.dataset import collate

SLOT_KEYS = ("image", "map", "labels")  # the large fixed-shape arrays that go through the slots


def _layout(sample: dict, batch_size: int, slots: int) -> tuple[dict, int]:
    """key → (offset, per-sample shape, dtype str) inside one worker's block, and the block's bytes."""
    layout, offset = {}, 0
    for key in SLOT_KEYS:
        if key not in sample:
            continue
        arr = sample[key].numpy()
        layout[key] = (offset, tuple(arr.shape), arr.dtype.str)
        offset += slots * batch_size * arr.nbytes
        offset = -(-offset // 64) * 64
    return layout, max(offset, 64)


def _views(buf, layout: dict, batch_size: int, slots: int) -> dict[str, np.ndarray]:
    return {
        key: np.ndarray((slots, batch_size, *shape), dtype=np.dtype(dt), buffer=buf, offset=off)
        for key, (off, shape, dt) in layout.items()
    }


def _worker_main(dataset, shm_name, layout, batch_size, slots, tasks, results, worker_id) -> None:
    from lyftprep.torch.train import _worker_init

    _worker_init(worker_id)
    torch.set_num_threads(1)
    shm = shared_memory.SharedMemory(name=shm_name)
    views = _views(shm.buf, layout, batch_size, slots)
    try:
        while True:
            task = tasks.get()
            if task is None:
                break
            batch_no, slot, indices = task
            try:
                # the image is decoded straight into its slot (no fresh allocation to fault in, no copy)
                # (a ShardDataset; any other map-style dataset goes through dataset[i] and a copy)
                layout_of = getattr(dataset, "image_layout", None)
                direct = (
                    "image" in views
                    and layout_of is not None
                    and layout_of() == (tuple(views["image"].shape[2:]), views["image"].dtype)
                )
                samples = [
                    dataset.get(i, image_out=views["image"][slot, j]) if direct else dataset[i]
                    for j, i in enumerate(int(k) for k in indices)
                ]
                in_slot = []
                for key, (_off, shape, dt) in layout.items():
                    if key == "image" and direct:
                        for s in samples:
                            s.pop(key)
                        in_slot.append(key)
                        continue
                    if all(
                        key in s and tuple(s[key].shape) == shape and s[key].numpy().dtype.str == dt for s in samples
                    ):
                        for j, s in enumerate(samples):
                            views[key][slot, j] = s.pop(key).numpy()
                        in_slot.append(key)
                small = {k: v.numpy() for k, v in collate(samples).items()}  # by value: small arrays pickle fast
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
            pass  # a caller still holds a batch view; the memory is freed with it


class ShardLoader:
    """Iterate batches of ``dataset`` (``collate``'s dict) built by ``workers`` processes (see the module doc)."""

    def __init__(
        self,
        dataset,
        batch_size: int,
        sampler: Iterable[int] | None = None,
        workers: int = 2,
        slots: int = 3,
        drop_last: bool = False,
        copy: bool = False,
        timeout_s: float = 300.0,
    ) -> None:
        if workers < 1 or slots < 2 or batch_size < 1:
            raise ValueError(f"ShardLoader: workers={workers} (>= 1), slots={slots} (>= 2), batch_size={batch_size}")
        self.dataset, self.batch_size, self.sampler = dataset, batch_size, sampler
        self.workers, self.slots, self.drop_last, self.copy, self.timeout_s = workers, slots, drop_last, copy, timeout_s
        self._procs: list = []
        self._tasks: list = []
        self._blocks: list[shared_memory.SharedMemory] = []
        self._views: list[dict[str, np.ndarray]] = []
        self._results = None
        self._finalizer = None

    def __len__(self) -> int:
        n = len(self.sampler) if self.sampler is not None else len(self.dataset)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    # ---- workers -------------------------------------------------------------------------------------------
    def _start(self) -> None:
        if self._procs:
            return
        from lyftprep.torch.train import worker_context

        ctx = worker_context()
        layout, nbytes = _layout(self.dataset[0], self.batch_size, self.slots)
        self._layout = layout
        self._results = ctx.Queue()
        for w in range(self.workers):
            shm = shared_memory.SharedMemory(create=True, size=nbytes)
            self._blocks.append(shm)
            self._views.append(_views(shm.buf, layout, self.batch_size, self.slots))
            q = ctx.Queue()
            self._tasks.append(q)
            p = ctx.Process(
                target=_worker_main,
                args=(self.dataset, shm.name, layout, self.batch_size, self.slots, q, self._results, w),
                daemon=True,
            )
            p.start()
            self._procs.append(p)
        self._finalizer = weakref.finalize(self, _cleanup, list(self._procs), list(self._tasks), list(self._blocks))

    def close(self) -> None:
        """Stop the workers and free the shared memory (also done at garbage collection)."""
        self._views.clear()
        if self._finalizer is not None:
            self._finalizer()
        self._procs, self._tasks, self._blocks, self._finalizer = [], [], [], None

    def __enter__(self) -> ShardLoader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _receive(self, pending: dict) -> None:
        try:
            item = self._results.get(timeout=self.timeout_s)
        except queue.Empty:
            dead = [i for i, p in enumerate(self._procs) if not p.is_alive()]
            raise RuntimeError(
                f"ShardLoader: no batch for {self.timeout_s:.0f} s" + (f"; worker(s) {dead} died" if dead else "")
            ) from None
        pending[item[0]] = item

    # ---- iteration -----------------------------------------------------------------------------------------
    def _index_batches(self) -> list[np.ndarray]:
        """The pass's batches as views of one int64 order array (8 bytes a sample: no Python int per index)."""
        if self.sampler is None:
            order = np.arange(len(self.dataset), dtype=np.int64)
        else:
            order = np.fromiter(iter(self.sampler), dtype=np.int64)
        batches = [order[i : i + self.batch_size] for i in range(0, order.size, self.batch_size)]
        if self.drop_last and batches and len(batches[-1]) < self.batch_size:
            batches.pop()
        return batches

    def __iter__(self) -> Iterator[dict]:
        self._start()
        batches = self._index_batches()
        n, w_count = len(batches), self.workers
        free = [deque(range(self.slots)) for _ in range(w_count)]
        pending: dict[int, tuple] = {}
        dispatched = received = 0
        held: tuple[int, int] | None = None  # (worker, slot) of the batch the caller holds
        try:
            for k in range(n):
                if held is not None:  # the caller asked for the next batch: the previous one's slot is free
                    free[held[0]].append(held[1])
                    held = None
                while dispatched < n and free[dispatched % w_count]:
                    w = dispatched % w_count
                    self._tasks[w].put((dispatched, free[w].popleft(), batches[dispatched]))
                    dispatched += 1
                while k not in pending:
                    self._receive(pending)
                _, w, slot, count, in_slot, small, error = pending.pop(k)
                received += 1
                if error is not None:
                    free[w].append(slot)
                    raise RuntimeError(f"ShardLoader worker {w} failed on batch {k}:\n{error}")
                batch = {key: torch.from_numpy(v) for key, v in small.items()}
                for key in in_slot:
                    t = torch.from_numpy(self._views[w][key][slot, :count])
                    batch[key] = t.clone() if self.copy else t
                held = (w, slot)
                yield batch
        finally:
            # a pass left early (break, error): collect what is still in flight so the next pass starts clean
            while received + len(pending) < dispatched and self._procs:
                try:
                    self._receive(pending)
                except RuntimeError:
                    break
            pending.clear()
