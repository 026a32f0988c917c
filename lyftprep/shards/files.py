"""A bounded, per-process cache of open shard files: every shard reader goes through it.

A reader over a whole dataset touches thousands of shard files; keeping each open would exhaust the common
``ulimit -n 1024`` after a few hundred shards, and reopening on every read costs a parse of the file's layout.
This keeps the most recently used ``limit`` files open (least recently used closed first) together with what
was parsed when they were opened. What was parsed (and verified) outlives the descriptor in a larger bounded
table keyed by the file's identity (device, inode, size, mtime), so reopening an evicted file costs an ``open``
and an ``fstat``, not a parse: random access over thousands of shards then runs nearly as fast as within one.
An entry in use is pinned, so eviction never closes a descriptor that another thread is reading from. After a
fork the child closes its inherited copies and starts empty. Files of a remote cache's bounded local copy (opened
with a ``fetch``) that its eviction has unlinked are closed within :data:`SWEEP_S` of a reader's next use of
the cache, so their blocks are freed and the local cache's bound holds on disk too, not only in its listing.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

DEFAULT_LIMIT = 128  # descriptors per process; LYFTPREP_OPEN_FILES overrides
PARSED_LIMIT = 4096  # files whose parse is remembered after their descriptor closed (~2 kB each)
SWEEP_S = 0.02  # how often open local copies of a remote cache are checked for having been evicted


@dataclass
class OpenFile:
    """An open read-only descriptor and whatever its opener parsed from the file."""

    path: str
    fd: int
    size: int
    parsed: Any = None
    checked: set[str] = field(default_factory=set)  # parts of the file a reader has verified since it was opened
    pins: int = 0
    closed: bool = False
    mirrored: bool = False  # a remote cache's local copy, which its eviction may unlink

    def pread(self, nbytes: int, offset: int) -> bytes:
        return os.pread(self.fd, nbytes, offset)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self.fd)


@dataclass
class RangedFile(OpenFile):
    """A file read by byte ranges where it lies (a remote cache's object, never fetched whole): ``read(start,
    end)`` returns those bytes. The shard indices it has verified are kept (``indices``), so a sample then costs
    one ranged read per array, not two."""

    read: Callable[[int, int], bytes] | None = None
    indices: dict[str, bytes] = field(default_factory=dict)

    def pread(self, nbytes: int, offset: int) -> bytes:
        end = min(self.size, offset + nbytes)
        return self.read(offset, end) if end > offset else b""  # type: ignore[misc]

    def close(self) -> None:
        self.closed = True


class RangedFiles:
    """The process's :class:`RangedFile` of each path, with what was parsed from it (bounded, least recently
    used dropped first; emptied after a fork: the readers it holds belong to the parent's event loop)."""

    def __init__(self, limit: int = PARSED_LIMIT) -> None:
        self.limit = limit
        self._files: OrderedDict[str, RangedFile] = OrderedDict()
        self._lock = threading.Lock()
        self._pid = os.getpid()

    def get(self, path: str, parse: Callable[[OpenFile], Any],
            ranges: Callable[[str], tuple[int, Callable[[int, int], bytes]]]) -> RangedFile:  # fmt: skip
        """The ranged file at ``path`` (``ranges(path)``: its size and its reader), parsed on first use."""
        with self._lock:
            if self._pid != os.getpid():
                self._files, self._pid = OrderedDict(), os.getpid()
            entry = self._files.get(path)
            if entry is not None:
                self._files.move_to_end(path)
                return entry
        size, read = ranges(path)
        entry = RangedFile(path, -1, int(size), read=read)
        entry.parsed = parse(entry)
        with self._lock:
            entry = self._files.setdefault(path, entry)
            self._files.move_to_end(path)
            while len(self._files) > self.limit:
                self._files.popitem(last=False)
        return entry

    def forget(self, path: str) -> None:
        with self._lock:
            self._files.pop(path, None)


class OpenFileCache:
    """LRU of open files, at most ``limit`` open at once (plus any pinned beyond it, closed when released)."""

    def __init__(self, limit: int | None = None) -> None:
        self.limit = max(1, int(limit or os.environ.get("LYFTPREP_OPEN_FILES", DEFAULT_LIMIT)))
        self._files: OrderedDict[str, OpenFile] = OrderedDict()
        self._parsed: OrderedDict[str, tuple[tuple, Any, set[str]]] = OrderedDict()  # path -> (stamp, parsed, checked)
        self._lock = threading.Lock()
        self._pid = os.getpid()
        self._mirrored = False  # it has opened local copies of a remote cache (checked every SWEEP_S)
        self._swept = 0.0
        self.opened = 0  # files opened so far (misses), for benchmarks

    @property
    def n_open(self) -> int:
        return len(self._files)

    @contextlib.contextmanager
    def open(
        self, path: str, parse: Callable[[OpenFile], Any] | None = None, fetch: Callable[[str], None] | None = None
    ) -> Iterator[OpenFile]:
        """The open file at ``path`` (opened and parsed on a miss), pinned for the ``with`` block; ``fetch(path)``
        runs before each open (a remote cache's local copy: fetched if absent, marked used)."""
        entry = self._acquire(path, parse, fetch)
        try:
            yield entry
        finally:
            self._release(entry)

    def _acquire(self, path: str, parse: Callable[[OpenFile], Any] | None,
                 fetch: Callable[[str], None] | None = None) -> OpenFile:  # fmt: skip
        with self._lock:
            self._after_fork()
            if self._mirrored and time.monotonic() - self._swept > SWEEP_S:
                self._close_unlinked()
            entry = self._files.get(path)
            if entry is not None:
                self._files.move_to_end(path)
                entry.pins += 1
                return entry
        fd = _open_read(path, fetch)
        st = os.fstat(fd)
        entry = OpenFile(path, fd, st.st_size, mirrored=fetch is not None)
        stamp = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, parse)
        with self._lock:
            known = self._parsed.get(path)
        if known is not None and known[0] == stamp:  # the same file parsed before: reuse what was parsed and checked
            entry.parsed, entry.checked = known[1], known[2]
        else:
            try:
                entry.parsed = parse(entry) if parse is not None else None
            except BaseException:
                entry.close()
                raise
        with self._lock:
            self._parsed[path] = (stamp, entry.parsed, entry.checked)
            self._parsed.move_to_end(path)
            while len(self._parsed) > PARSED_LIMIT:
                self._parsed.popitem(last=False)
            self._after_fork()
            existing = self._files.get(path)
            if existing is not None:  # another thread opened it meanwhile: keep one
                entry.close()
                existing.pins += 1
                self._files.move_to_end(path)
                return existing
            entry.pins = 1
            self._files[path] = entry
            self.opened += 1
            if entry.mirrored:
                self._mirrored = True
                self._close_unlinked()
            self._evict()
        return entry

    def _release(self, entry: OpenFile) -> None:
        with self._lock:
            entry.pins -= 1
            if entry.pins == 0 and self._files.get(entry.path) is not entry:
                entry.close()  # evicted while pinned
            else:
                self._evict()

    def _evict(self) -> None:
        while len(self._files) > self.limit:
            for path, candidate in self._files.items():
                if candidate.pins == 0:
                    del self._files[path]
                    candidate.close()
                    break
            else:
                return  # every entry is pinned: over the limit until one is released

    def _close_unlinked(self) -> None:
        """Close unused local copies that the local cache has evicted (their blocks stay allocated while open)."""
        self._swept = time.monotonic()
        for path, candidate in list(self._files.items()):
            if candidate.mirrored and candidate.pins == 0:
                try:
                    gone = os.fstat(candidate.fd).st_nlink == 0
                except OSError:
                    gone = True
                if gone:
                    del self._files[path]
                    candidate.close()

    def _after_fork(self) -> None:
        if self._pid != os.getpid():
            for entry in self._files.values():  # the child's copies of the parent's descriptors (the parent's own
                with contextlib.suppress(OSError):  # stay open): close them so the child's count starts at zero
                    os.close(entry.fd)
            self._files = OrderedDict()
            self._parsed = OrderedDict()
            self._pid = os.getpid()

    def forget(self, path: str) -> None:
        """Close ``path`` if it is open and unused (a file about to be replaced or removed)."""
        with self._lock:
            self._parsed.pop(path, None)
            entry = self._files.get(path)
            if entry is not None and entry.pins == 0:
                del self._files[path]
                entry.close()

    def close_all(self) -> None:
        with self._lock:
            for entry in list(self._files.values()):
                if entry.pins == 0:
                    entry.close()
            self._files = OrderedDict((p, e) for p, e in self._files.items() if not e.closed)


def _open_read(path: str, fetch: Callable[[str], None] | None) -> int:
    flags = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0)
    if fetch is None:
        return os.open(path, flags)
    fetch(path)
    try:
        return os.open(path, flags)
    except FileNotFoundError:  # evicted by another process between the fetch and the open: once more
        fetch(path)
        return os.open(path, flags)


_CACHE: OpenFileCache | None = None


def shard_files() -> OpenFileCache:
    """The process's one cache of open shard files."""
    global _CACHE
    if _CACHE is None:
        _CACHE = OpenFileCache()
    return _CACHE


@functools.cache
def ranged_files() -> RangedFiles:
    """The process's one table of shard files read by byte ranges."""
    return RangedFiles()


def read_exact(entry: OpenFile, nbytes: int, offset: int, what: str) -> bytes:
    """``nbytes`` at ``offset`` of an open file, or an error naming ``what`` when the file is shorter."""
    from lyftprep.errors import CacheError

    raw = entry.pread(nbytes, offset)
    if len(raw) != nbytes:
        raise CacheError(f"shard file '{entry.path}'", f"truncated: {what} needs bytes {offset}..{offset + nbytes}")
    return raw
