"""The local disk cache of remote files: atomic arrival, one download per file across processes, LRU eviction
that spares indices, recently used files and the file being added, room made (or refused) before a download."""

from __future__ import annotations

import multiprocessing
import os
import threading

import pytest

from lyftprep.cache.mirror import LocalMirror, parse_bytes
from lyftprep.errors import CacheError, CatalogError

SHARD = "sources/s/static/x.s000000-000000.abcdefabcdef.features.zarr.zip"


def _writer(data: bytes, calls: list | None = None):
    def download(tmp: str) -> None:
        if calls is not None:
            calls.append(tmp)
        with open(tmp, "wb") as fh:
            fh.write(data)

    return download


def test_get_downloads_once_and_renames_into_place(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=10**6)
    path = os.path.join(m.folder("s3://b/c"), *SHARD.split("/"))
    calls: list = []
    assert m.get(path, _writer(b"abc", calls)) == path
    assert m.get(path, _writer(b"xyz", calls)) == path
    assert open(path, "rb").read() == b"abc" and len(calls) == 1
    assert open(os.path.join(m.folder("s3://b/c"), "ROOT")).read().strip() == "s3://b/c"


def test_a_failed_download_leaves_nothing(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=10**6)
    path = str(tmp_path / "root" / "f")

    def bad(tmp: str) -> None:
        open(tmp, "wb").write(b"partial")
        raise ValueError("checksum")

    with pytest.raises(ValueError):
        m.get(path, bad)
    assert not os.path.exists(path) and os.listdir(tmp_path / "root") == []


class _Observed(LocalMirror):
    """A mirror whose processes count their arrivals at the download lock (the call, before it is taken)."""

    def __init__(self, directory: str, arrived, everyone) -> None:
        super().__init__(directory, max_bytes=10**6)
        self.arrived, self.everyone = arrived, everyone

    def locked_path(self, path: str):
        with self.arrived.get_lock():
            self.arrived.value += 1
            if self.arrived.value == N_RACERS:
                self.everyone.set()
        return super().locked_path(path)


N_RACERS = 3


def _race(directory: str, path: str, log: str, arrived, everyone) -> None:
    def download(tmp: str) -> None:
        with open(log, "a") as fh:
            fh.write("x")
        # every process has found the file absent and come to the lock before this download ends: without the
        # lock each of them would download it too
        if not everyone.wait(60):
            raise RuntimeError("the other processes never came to the download lock")
        with open(tmp, "wb") as fh:
            fh.write(b"data")

    _Observed(directory, arrived, everyone).get(path, download)


def test_processes_fetching_one_file_download_it_once(tmp_path):
    path, log = str(tmp_path / "r" / "shard"), str(tmp_path / "downloads")
    ctx = multiprocessing.get_context("spawn")
    arrived, everyone = ctx.Value("i", 0), ctx.Event()
    procs = [ctx.Process(target=_race, args=(str(tmp_path), path, log, arrived, everyone)) for _ in range(N_RACERS)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert all(p.exitcode == 0 for p in procs)
    assert arrived.value == N_RACERS  # all of them needed the file at once
    assert open(log).read() == "x" and open(path, "rb").read() == b"data"


def _put(m: LocalMirror, root: str, key: str, size: int, used: float | None = None) -> str:
    """A file of ``size`` bytes last used at ``used`` (seconds since 1970; None: now)."""
    path = os.path.join(root, *key.split("/"))
    m.get(path, _writer(b"x" * size), evictable=False)
    if used is not None:
        os.utime(path, (used, used))
    return path


def test_eviction_is_lru_spares_indices_and_recent_files(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=1000, grace_s=60)
    root = m.folder("s3://b/c")
    old = [_put(m, root, SHARD.replace("s000000", f"s00000{i}"), 300, 1000.0 + i) for i in range(3)]
    index = _put(m, root, "sources/s/index/index.abcdefabcdef.readers.npy", 300, 10.0)
    recent = _put(m, root, SHARD.replace("s000000", "s000009"), 300)  # used just now
    removed = m.evict()
    assert removed == 900  # 1500 bytes held: the oldest shards go until at most 90 % of 1000 is left
    assert not any(os.path.exists(p) for p in old)
    assert os.path.exists(index) and os.path.exists(recent)  # an index is never evicted, a recent file neither
    assert m.evict() == 0  # 600 bytes: under the bound


def test_a_file_in_use_survives_its_eviction(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=10, grace_s=0)
    root = m.folder("s3://b/c")
    path = _put(m, root, SHARD, 100, 1000.0)
    fh = open(path, "rb")
    m.evict()
    assert not os.path.exists(path) and fh.read() == b"x" * 100  # unlinked; the open descriptor still reads
    fh.close()


def _held(m: LocalMirror) -> int:
    return sum(e.size for e, _ in m.entries())


def test_a_fetch_makes_room_before_it_downloads_and_the_bound_holds_throughout(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=1000, grace_s=0)
    root = m.folder("s3://b/c")
    old = [_put(m, root, SHARD.replace("s000000", f"s00000{i}"), 300, 1000.0 + i) for i in range(3)]
    during: list[int] = []

    def download(tmp: str) -> None:
        during.append(_held(m))  # the old files have gone and the arriving bytes are reserved
        with open(tmp, "wb") as fh:
            fh.write(b"y" * 400)

    new = os.path.join(root, *SHARD.replace("s000000", "s000007").split("/"))
    m.get(new, download, size=400)
    assert during and during[0] <= 1000
    assert not os.path.exists(old[0]) and os.path.exists(old[2]) and os.path.exists(new)
    assert _held(m) <= 1000 and not [e for e, _ in m.entries() if os.path.basename(e.path).startswith(".tmp-")]


def test_a_fetch_that_cannot_make_room_says_so_and_leaves_nothing(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=1000, grace_s=0)
    root = m.folder("s3://b/c")
    index = _put(m, root, "sources/s/index/index.abcdefabcdef.readers.npy", 800, 10.0)
    new = os.path.join(root, *SHARD.split("/"))
    calls: list = []
    with pytest.raises(CacheError, match=r"local cache .*no room for .*features.zarr.zip.*300 bytes"):
        m.get(new, _writer(b"z" * 300, calls), size=300)
    assert calls == [] and not os.path.exists(new) and os.path.exists(index)
    assert sorted(os.listdir(os.path.dirname(new))) == []  # no placeholder, no temporary file


def test_a_fetch_waits_for_room_that_files_in_use_hold_for_longer_than_their_grace(tmp_path):
    """A uniform shuffle at a fast store's rate keeps every file of a small bound in its grace; a fetch then waits
    until one leaves it (its reader moved on) instead of failing once one grace has passed."""
    m = LocalMirror(str(tmp_path), max_bytes=1000, grace_s=0.02)
    root = m.folder("s3://b/c")
    used = _put(m, root, SHARD, 800, 4_102_444_800.0)  # last used in 2100: in its grace throughout (no clock read)
    new = os.path.join(root, *SHARD.replace("s000000", "s000001").split("/"))
    calls: list = []
    outcome: list = []
    looked = threading.Event()
    make_room, tries = m._make_room, []

    def counted(size: int):
        tries.append(size)
        if len(tries) >= 3:  # it has found no room, and looked again, twice
            looked.set()
        return make_room(size)

    m._make_room = counted  # type: ignore[method-assign]

    def fetch() -> None:
        try:
            outcome.append(m.get(new, _writer(b"n" * 300, calls), size=300))
        except CacheError as exc:
            outcome.append(exc)
        looked.set()

    fetcher = threading.Thread(target=fetch)
    fetcher.start()
    assert looked.wait(60)
    assert outcome == [] and calls == [] and os.path.exists(used)  # waiting: neither failed nor evicted it
    os.utime(used, (1000.0, 1000.0))  # no longer used: out of its grace
    fetcher.join(60)
    assert outcome == [new] and len(calls) == 1 and not os.path.exists(used)
    assert _held(m) <= 1000


def test_leftovers_of_a_dead_download_are_removed(tmp_path):
    m = LocalMirror(str(tmp_path), max_bytes=10, grace_s=0)
    folder = tmp_path / "root"
    folder.mkdir()
    ctx = multiprocessing.get_context("spawn")
    dead = ctx.Process(target=os.getpid)
    dead.start()
    dead.join(60)
    for name in (f".tmp-{dead.pid}-abc-x.features.zarr.zip", f".tmp-{dead.pid}-abc-reserve"):
        (folder / name).write_bytes(b"p" * 100)
    mine = folder / f".tmp-{os.getpid()}-def-reserve"
    mine.write_bytes(b"q" * 100)  # this process's: a download in flight
    m.evict()
    assert sorted(os.listdir(folder)) == [mine.name]


def test_parse_bytes():
    assert parse_bytes("20GB") == 20 * 10**9 and parse_bytes("512MiB") == 512 * 2**20 and parse_bytes("10") == 10
    with pytest.raises(CatalogError, match="local cache size"):
        parse_bytes("lots")
