"""Lock tokens (issue 23): what a worker process checks before each publish, that the build still holds the
cache's lock — a filesystem's lock file by its owner id, an object store's lock by its generation and record."""

from __future__ import annotations

import os
import pickle
import uuid

import pytest

from lyftprep.cache.fs import LocalCacheFS
from lyftprep.cache.lock import file_lock
from lyftprep.cache.objlock import ObjectLock
from lyftprep.cache.remote import RemoteCacheFS
from lyftprep.errors import LockLost


def test_a_file_lock_token_sees_the_lock_file_replaced(tmp_path):
    fs = LocalCacheFS(str(tmp_path), fsync=False)
    with file_lock(str(tmp_path), log=lambda *_: None) as held:
        token = pickle.loads(pickle.dumps(held.token()))  # it travels to the workers
        token.verify(fs)
        held.check()
        os.remove(tmp_path / ".lock")
        with pytest.raises(LockLost, match=r"\.lock was removed"):
            token.verify(fs)
        with file_lock(str(tmp_path), wait=False) as other:  # a new lock file: the kernel lets a second holder in
            other.check()
            with pytest.raises(LockLost, match=r"\.lock now names pid \d+ on "):
                held.check()
        with pytest.raises(LockLost, match="now names"):  # the other holder's file, even after it ended
            token.verify(fs)
    with file_lock(str(tmp_path), wait=False) as again:  # a fresh acquisition: a fresh owner id
        assert again.token() != token


class Clock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_an_object_lock_token_sees_a_takeover_and_a_replaced_record():
    fs, clock = RemoteCacheFS(f"memory://tok-{uuid.uuid4().hex}", local_cache="/nonexistent"), Clock()
    held, later = ObjectLock(fs, ttl_s=10, clock=clock), ObjectLock(fs, ttl_s=10, clock=clock)
    assert held.try_acquire() is None
    token = pickle.loads(pickle.dumps(held.token()))
    token.verify(fs)
    held.check()
    clock.t += 11  # not renewed: expired
    assert later.try_acquire() is None
    with pytest.raises(LockLost, match=r"taken over by pid \d+"):
        token.verify(fs)
    with pytest.raises(LockLost):
        held.check()
    assert held.lost  # and it stays lost: the release leaves the new holder's objects alone
    held.release()
    later.token().verify(fs)
    fs.write_bytes(later.key(later.generation), b"{}")  # a storage without conditional puts overwrote it
    with pytest.raises(LockLost, match="replaced or released"):
        later.token().verify(fs)
