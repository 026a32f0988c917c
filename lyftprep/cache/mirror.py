"""A size-bounded local disk cache of a remote cache's files, shared by every process on one machine.

Readers of an object-store cache never read objects piecemeal: a shard file is fetched whole once into
``<dir>/<root id>/<key>`` and then read like a local cache's file (pread through the open-file cache). What
makes it safe with several loader workers and several processes:

* **atomic arrival**: a file is downloaded to a temporary name in its final folder, checked, then renamed into
  place; a reader never sees a partial file, and a download killed midway leaves a ``.tmp-<pid>-`` file that a
  later eviction removes (once its process is gone).
* **one download per file**: a downloader holds an fcntl lock (one of 256 lock files, by hash of the path) and
  looks again once it has it, so processes that need the same shard at once download it once.
* **the bound holds at every moment**: a download whose size is known (the manifest's) first makes room for
  it under one machine-wide lock, evicting least recently used files (a file's mtime is its last use: every
  :meth:`LocalMirror.get` touches it) until it fits, and reserves its bytes (a sparse placeholder
  file, counted until the file is in place), so concurrent downloads never overfill the disk together. A
  fetch that cannot make room raises a :class:`~lyftprep.errors.CacheError` saying what holds the space,
  instead of overfilling the disk. Only shard parts are evictable (the caller's ``evictable``); indices and
  map rasters are kept, since every reader of the cache needs them.
* **grace**: a file used within the last ``grace_s`` seconds (default 0.25) is not evicted: the time between a
  reader being handed a path and opening it. It is seconds, not minutes: a shuffled epoch touches every
  shard within minutes, and a longer grace let such an epoch overfill the cache tenfold (issue 25). Room a
  fetch needs that only files in their grace hold is waited for, and so is room held by other processes'
  downloads in flight (until they are in place and evictable): a file leaves its grace unless it is used again,
  and readers waiting for room use nothing, so a fast uniform shuffle through a small bound (every file used
  within the last ``grace_s``) waits instead of failing. A file another process
  already has open may go (unlinking leaves its open descriptor valid on POSIX); its blocks are freed when
  the reader closes it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from lyftprep.errors import CacheError, CatalogError

DEFAULT_BYTES = 32 * 2**30  # LYFTPREP_LOCAL_CACHE_BYTES overrides
DEFAULT_GRACE_S = 0.25  # LYFTPREP_LOCAL_CACHE_GRACE_S overrides
LOW_WATER = 0.9
TMP = ".tmp-"
RESERVE = "reserve"  # ``.tmp-<pid>-<id>-reserve``: the bytes a download of ``.tmp-<pid>-<id>-<name>`` will take
LOCKS = ".locks"
IN_FLIGHT_WAIT_S = 600.0  # the longest a fetch waits for room that downloads in flight or files in use hold
STALE_TMP_S = 3600.0  # a temporary file of an unknown process, or of an older lyftprep, older than this goes
_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9, "t": 10**12,
          "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}  # fmt: skip


def default_dir() -> str:
    """``$LYFTPREP_LOCAL_CACHE``, else ``$XDG_CACHE_HOME/lyftprep`` (``~/.cache/lyftprep``)."""
    env = os.environ.get("LYFTPREP_LOCAL_CACHE")
    if env:
        return os.path.abspath(os.path.expanduser(env))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "lyftprep")


def parse_bytes(text: str | int) -> int:
    """``20GB``, ``512MiB``, ``1000000`` → bytes."""
    if isinstance(text, int):
        return text
    s = str(text).strip().lower().replace(" ", "")
    num = s.rstrip("abcdefghijklmnopqrstuvwxyz")
    unit = s[len(num) :]
    if not num or unit not in _UNITS:
        raise CatalogError(f"local cache size {text!r}", "expected a number of bytes such as 20GB or 512MiB")
    return int(float(num) * _UNITS[unit])


def default_bytes() -> int:
    env = os.environ.get("LYFTPREP_LOCAL_CACHE_BYTES")
    return parse_bytes(env) if env else DEFAULT_BYTES


@dataclass(frozen=True)
class Entry:
    path: str
    size: int
    used: float  # mtime: the last use


class LocalMirror:
    """The local copies under ``directory`` (picklable: plain settings; every process opens its own locks)."""

    def __init__(self, directory: str | None = None, max_bytes: int | None = None,
                 grace_s: float | None = None) -> None:  # fmt: skip
        self.directory = os.path.abspath(directory) if directory else default_dir()
        self.max_bytes = int(max_bytes if max_bytes is not None else default_bytes())
        env = os.environ.get("LYFTPREP_LOCAL_CACHE_GRACE_S")
        self.grace_s = float(grace_s if grace_s is not None else env if env else DEFAULT_GRACE_S)

    def __repr__(self) -> str:
        return f"LocalMirror({self.directory!r}, max_bytes={self.max_bytes})"

    def folder(self, root: str) -> str:
        """The folder that mirrors the remote root ``root`` (named by a hash of its URL; ``ROOT`` names it)."""
        folder = os.path.join(self.directory, hashlib.sha256(root.encode()).hexdigest()[:16])
        marker = os.path.join(folder, "ROOT")
        if not os.path.exists(marker):
            os.makedirs(folder, exist_ok=True)
            tmp = os.path.join(folder, f"{TMP}{uuid.uuid4().hex[:8]}-ROOT")
            with open(tmp, "w") as fh:
                fh.write(root + "\n")
            os.replace(tmp, marker)
        return folder

    # ---- locks ----------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _locked(self, name: str) -> Iterator[None]:
        folder = os.path.join(self.directory, LOCKS)
        os.makedirs(folder, exist_ok=True)
        with open(os.path.join(folder, name), "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def locked_path(self, path: str):
        """The download lock of one file (256 stripes)."""
        return self._locked(hashlib.sha256(path.encode()).hexdigest()[:2])

    # ---- files ----------------------------------------------------------------------------------------------
    @staticmethod
    def touch(path: str) -> bool:
        """Mark ``path`` used now; False when it is not there."""
        try:
            os.utime(path)
            return True
        except FileNotFoundError:
            return False

    def temp_path(self, path: str) -> str:
        """A temporary name next to ``path``, naming this process (so an eviction can tell a dead download)."""
        folder, name = os.path.split(path)
        os.makedirs(folder, exist_ok=True)
        return os.path.join(folder, f"{TMP}{os.getpid()}-{uuid.uuid4().hex[:10]}-{name}")

    def get(self, path: str, download: Callable[[str], None], evictable: bool = True, size: int | None = None) -> str:
        """``path`` (inside this mirror), downloaded first by ``download(tmp)`` when absent. ``download`` writes
        the file at ``tmp`` and raises when what arrived is wrong (the temporary file is then removed). ``size``
        (the bytes that will arrive, when known) makes room and reserves it before the download, so the bound
        holds throughout; a CacheError when there is no room to make."""
        if self.touch(path):
            return path
        with self.locked_path(path):
            if self.touch(path):  # another process fetched it while this one waited
                return path
            tmp = self.temp_path(path)
            reserved = self.reserve(tmp, int(size)) if size is not None else None
            try:
                download(tmp)
                os.replace(tmp, path)
            finally:
                for leftover in (tmp, reserved):
                    if leftover is not None:
                        with contextlib.suppress(FileNotFoundError):
                            os.remove(leftover)
        if evictable and size is None:
            self.evict(keep=path)
        return path

    def reserve(self, tmp: str, size: int) -> str:
        """Make room for ``size`` more bytes and hold it with a placeholder next to ``tmp`` (removed by the caller
        once the file is in place). Room held by files in their grace or by other downloads in flight is waited
        for (at most ``IN_FLIGHT_WAIT_S`` in all); room that only indices and map rasters hold is a CacheError."""
        folder, name = os.path.split(tmp)
        placeholder = os.path.join(folder, f"{TMP}{_tmp_id(name)}-{RESERVE}")
        start = time.time()
        while True:
            with self._locked("evict"):
                short, wait_s, in_flight = self._make_room(size)
                if short <= 0:
                    with open(placeholder, "wb") as fh:
                        fh.truncate(size)  # sparse: counted at its size, no blocks written
                    return placeholder
            waited = time.time() - start
            if waited >= IN_FLIGHT_WAIT_S or (wait_s is None and not in_flight):
                self._no_room(tmp, size, short)
            # a file in its grace leaves it (used again: it is being read, and its reader moves on), another
            # download in flight can be evicted once in place; waiting for the grace alone, then failing, made a
            # uniform shuffle at a fast store's rate fail while every file was in use (bench_bucket_epoch)
            time.sleep(min(max(wait_s, 0.01), 0.05) if wait_s is not None else 0.02)

    def _no_room(self, tmp: str, size: int, short: int) -> None:
        held = sum(e.size for e, _ in self.entries())
        name = os.path.basename(tmp).split("-", 3)[-1]
        raise CacheError(
            f"local cache '{self.directory}'",
            f"no room for '{name}' ({size:,} bytes): it holds {held:,} of its {self.max_bytes:,}-byte bound and "
            f"{short:,} more would have to go, but the rest is indices and map rasters, downloads in flight or files "
            f"used in the last {self.grace_s:g} s; raise LYFTPREP_LOCAL_CACHE_BYTES (local_cache_bytes=) or read "
            "fewer shards at once (EpochSampler order='shard_blocks' with a smaller window)",
        )

    # ---- eviction -------------------------------------------------------------------------------------------
    def entries(self) -> Iterator[tuple[Entry, str]]:
        """(entry, path relative to its root folder) of every file, temporary files included."""
        for dirpath, dirnames, names in os.walk(self.directory):
            if dirpath == self.directory:
                dirnames[:] = [d for d in dirnames if d != LOCKS]
            for n in names:
                p = os.path.join(dirpath, n)
                with contextlib.suppress(FileNotFoundError):
                    st = os.stat(p)
                    rel = os.path.relpath(p, self.directory).replace(os.sep, "/").split("/", 1)[-1]
                    yield Entry(p, st.st_size, st.st_mtime), rel

    def evict(self, keep: str | None = None) -> int:
        """Remove least recently used shard parts (the only evictable files) until the mirror holds at most 90 %
        of its bound (when it holds more than the bound); returns the bytes removed."""
        with self._locked("evict"):
            return self._evict_locked(0, keep)[1]

    def _make_room(self, size: int) -> tuple[int, float | None, bool]:
        """Under the evict lock: evict until ``size`` more bytes fit the bound. Returns (bytes still short,
        seconds until the oldest file in its grace leaves it or None, whether other downloads are in flight)."""
        short, _, wait_s, in_flight = self._evict_locked(size, None)
        return short, wait_s, in_flight

    def _evict_locked(self, size: int, keep: str | None) -> tuple[int, int, float | None, bool]:
        from lyftprep.cache.layout import is_shard_part

        now = time.time()
        total, candidates, reserved_ids = 0, [], set()
        scanned = list(self.entries())
        for entry, _ in scanned:
            name = os.path.basename(entry.path)
            if name.startswith(TMP) and name.endswith(f"-{RESERVE}"):
                reserved_ids.add(_tmp_id(name))
        for entry, rel in scanned:
            name = os.path.basename(entry.path)
            if name.startswith(TMP):
                if _tmp_dead(name, now - entry.used):  # a download killed midway, or its reservation
                    with contextlib.suppress(FileNotFoundError):
                        os.remove(entry.path)
                    continue
                if not name.endswith(f"-{RESERVE}") and _tmp_id(name) in reserved_ids:
                    continue  # a download in flight: its reservation counts for it
            total += entry.size
            if entry.path != keep and not name.startswith(TMP) and is_shard_part(rel):
                candidates.append(entry)
        if total + size <= self.max_bytes:
            return 0, 0, None, bool(reserved_ids)
        removed, wait_s = 0, None
        target = self.max_bytes - size if size else self.max_bytes * LOW_WATER  # a fetch evicts only its room
        for entry in sorted(candidates, key=lambda e: e.used):
            if total <= target:
                break
            if now - entry.used < self.grace_s:
                if total + size > self.max_bytes:  # only files in their grace hold the room: wait for the oldest
                    wait_s = self.grace_s - (now - entry.used)
                break  # everything after it is more recent still
            with contextlib.suppress(FileNotFoundError):
                os.remove(entry.path)
                total -= entry.size
                removed += entry.size
        return max(0, total + size - self.max_bytes), removed, wait_s, bool(reserved_ids)


def _tmp_id(name: str) -> str:
    """``<pid>-<id>`` of ``.tmp-<pid>-<id>-<name>`` (shared by a download and its reservation)."""
    return "-".join(name[len(TMP) :].split("-", 2)[:2])


def _tmp_dead(name: str, age_s: float) -> bool:
    """A temporary file whose process is gone (or, of an unknown process, older than :data:`STALE_TMP_S`)."""
    pid = name[len(TMP) :].split("-", 1)[0]
    if pid.isdigit() and len(pid) <= 7:
        return not pid_alive(int(pid))
    return age_s > STALE_TMP_S


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this machine still runs."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
