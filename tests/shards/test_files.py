"""The bounded open-file cache: at most ``limit`` descriptors, least recently used closed first, never one in use."""

from __future__ import annotations

import os

import pytest

from lyftprep.shards.files import OpenFileCache, read_exact


@pytest.fixture
def files(tmp_path):
    paths = []
    for i in range(10):
        p = tmp_path / f"f{i}"
        p.write_bytes(bytes([i]) * 16)
        paths.append(str(p))
    return paths


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_at_most_limit_descriptors_lru_first(files):
    cache = OpenFileCache(limit=3)
    base = _open_fds()
    for p in files:
        with cache.open(p) as f:
            assert read_exact(f, 1, 0, "byte") == bytes([int(p[-1])])
        assert cache.n_open <= 3 and _open_fds() - base <= 3
    with cache.open(files[-1]):  # most recent: still open, not reopened
        pass
    assert cache.opened == len(files)
    with cache.open(files[0]):  # evicted long ago: reopened
        pass
    assert cache.opened == len(files) + 1
    cache.close_all()
    assert _open_fds() == base


def test_a_pinned_file_is_never_closed_under_its_reader(files):
    cache = OpenFileCache(limit=1)
    with cache.open(files[0]) as first:
        for p in files[1:5]:
            with cache.open(p):
                pass
        assert read_exact(first, 4, 0, "bytes") == b"\x00" * 4  # still readable
    assert cache.n_open <= 1


def test_parse_runs_once_per_open(files):
    calls = []
    cache = OpenFileCache(limit=4)
    for _ in range(3):
        with cache.open(files[0], lambda e: calls.append(e.path) or len(calls)) as f:
            assert f.parsed == 1
    assert calls == [files[0]]


def test_a_forked_child_starts_empty_and_keeps_its_bound(files):
    cache = OpenFileCache(limit=2)
    for p in files[:2]:
        with cache.open(p):
            pass
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: inherited copies closed, then its own bound
        try:
            with cache.open(files[5]) as f:
                ok = cache.n_open == 1 and read_exact(f, 1, 0, "byte") == b"\x05"
            os.write(w, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.waitpid(pid, 0)
    assert os.read(r, 1) == b"1"
    assert cache.n_open == 2  # the parent's are untouched


def test_an_evicted_file_reopens_without_a_new_parse_unless_it_changed(files):
    calls = []

    def parse(entry):
        calls.append(entry.path)
        return len(calls)

    cache = OpenFileCache(limit=1)
    for p in (files[0], files[1], files[0]):  # files[0] evicted by files[1], then reopened
        with cache.open(p, parse):
            pass
    assert calls == [files[0], files[1]] and cache.opened == 3
    with open(files[0], "ab") as fh:  # the file changes (size, mtime): parsed again
        fh.write(b"more")
    with cache.open(files[1], parse), cache.open(files[0], parse) as f:
        assert f.size == 20
    assert calls == [files[0], files[1], files[0]]


def test_local_copies_the_cache_unlinked_are_closed_at_the_next_open(files):
    """A remote cache's local copy (opened with a fetch) that its eviction removed holds its blocks while open:
    the next open of such a copy closes it (not one in use, not a plain local file)."""
    cache = OpenFileCache(limit=8)
    fetched: list[str] = []
    with cache.open(files[0], fetch=fetched.append):
        pass
    with cache.open(files[1]):  # a local cache's file: never fetched, never closed for this
        pass
    pinned = cache.open(files[2], fetch=fetched.append)
    pinned.__enter__()
    for p in files[:3]:
        os.remove(p)
    with cache.open(files[3], fetch=fetched.append):
        pass
    assert cache.n_open == 3 and fetched == [files[0], files[2], files[3]]  # files[0] closed; 1 and 2 kept
    pinned.__exit__(None, None, None)
