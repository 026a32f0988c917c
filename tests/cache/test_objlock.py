"""The object-store lock's logic on fsspec's in-memory filesystem: generations, expiry and takeover, renewal,
a lost lock, and the refusal where a storage cannot do conditional puts."""

from __future__ import annotations

import json
import threading
import uuid

import fsspec
import pytest
from fsspec.implementations.memory import MemoryFileSystem

from lyftprep.cache.objlock import ObjectLock, object_lock
from lyftprep.cache.remote import RemoteCacheFS
from lyftprep.errors import BuildError


class Clock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _fs(protocol: str = "memory") -> RemoteCacheFS:
    return RemoteCacheFS(f"{protocol}://lock-{uuid.uuid4().hex}", local_cache="/nonexistent")


def test_one_holder_at_a_time_then_the_next_generation():
    fs, clock = _fs(), Clock()
    a, b = ObjectLock(fs, ttl_s=10, clock=clock), ObjectLock(fs, ttl_s=10, clock=clock)
    assert a.try_acquire() is None and a.generation == 0
    holder = b.try_acquire()
    assert holder is not None and holder.owner == a.owner and b.generation is None
    a.release()
    assert b.try_acquire() is None and b.generation == 1 and b.took_over is None
    assert a.generations() == [1]  # older generations go, the highest is never reused


def test_an_expired_lock_is_taken_over_and_its_holder_learns_it_lost():
    fs, clock = _fs(), Clock()
    dead, next_build = ObjectLock(fs, ttl_s=10, clock=clock), ObjectLock(fs, ttl_s=10, clock=clock)
    assert dead.try_acquire() is None
    clock.t += 5
    assert next_build.try_acquire() is not None  # renewed 5 s ago for 10 s: still held
    clock.t += 6
    assert next_build.try_acquire() is None and next_build.took_over.owner == dead.owner
    assert dead.renew() is False and "taken over" in dead.lost
    with pytest.raises(BuildError, match="lost the cache lock"):
        dead.check()
    next_build.check()


def test_renewal_extends_the_expiry():
    fs, clock = _fs(), Clock()
    a, b = ObjectLock(fs, ttl_s=10, clock=clock), ObjectLock(fs, ttl_s=10, clock=clock)
    assert a.try_acquire() is None
    for _ in range(5):
        clock.t += 8
        assert a.renew()
    assert b.try_acquire() is not None  # 40 s after it was taken: still held


def test_wait_false_refuses_and_a_timeout_gives_up():
    fs = _fs()
    with object_lock(fs, log=lambda *_: None):
        with pytest.raises(BuildError, match=r"is locked by pid \d+ on .*try again when it has finished"):
            ObjectLock(fs).acquire(wait=False)
        lines = []
        with pytest.raises(BuildError, match="wait for that build to finish"):
            ObjectLock(fs).acquire(lines.append, timeout_s=0.2)
        assert lines and lines[0].startswith("waiting for the cache lock held by")
    ObjectLock(fs).acquire(wait=False)  # released at the end of the with


def test_the_heartbeat_renews_a_held_lock():
    """The clock jumps past the expiry the lock was taken with; only a renewal made after the jump (an event the
    heartbeat sets, awaited with a wide margin) keeps another build out."""
    fs, clock = _fs(), Clock()
    jumped, renewed_after = threading.Event(), threading.Event()
    write = fs.write_bytes

    def watching(key, data):
        write(key, data)
        if jumped.is_set() and json.loads(data)["expires"] > clock.t:
            renewed_after.set()

    fs.write_bytes = watching
    lock = ObjectLock(fs, ttl_s=0.3, clock=clock)  # a beat every 0.1 s of real time
    lock.acquire(log=lambda *_: None)
    try:
        assert ObjectLock(fs, ttl_s=0.3, clock=clock).try_acquire() is not None
        clock.t += 10.0  # three dozen TTLs later: expired unless renewed
        jumped.set()
        assert renewed_after.wait(timeout=60), "the heartbeat never renewed the lock"
        holder = ObjectLock(fs, ttl_s=0.3, clock=clock).try_acquire()
        assert holder is not None and holder.owner == lock.owner
    finally:
        lock.release()
    assert lock.record(0).released


class _NoConditions(MemoryFileSystem):
    """A storage that silently ignores "create only if absent"."""

    protocol = ("memnocond",)

    def pipe_file(self, path, value, mode="overwrite", **kwargs):
        return super().pipe_file(path, value, mode="overwrite", **kwargs)


def test_without_conditional_puts_a_second_build_is_refused_with_a_reason():
    fsspec.register_implementation("memnocond", _NoConditions, clobber=True)
    fs = _fs("memnocond")
    with object_lock(fs, log=lambda *_: None):
        with pytest.raises(BuildError, match="cannot do conditional writes, so a second build is refused"):
            ObjectLock(fs).acquire(timeout_s=5)
    with object_lock(fs, log=lambda *_: None):  # free again: taken (best effort, without a condition)
        pass
