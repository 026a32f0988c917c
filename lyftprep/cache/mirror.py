"""A size-bounded local disk cache of a remote cache's files, shared by every process on one machine.

Readers of an object-store cache never read objects piecemeal: a shard file is fetched whole once into
``<dir>/<root id>/<key>`` and then read like a local cache's file (pread through the open-file cache). What
makes it safe with several loader workers and several processes:

* **atomic arrival**: a file is downloaded to a temporary name in its final folder, checked, then renamed into
  place; a reader never sees a partial file, and a download killed midway leaves a ``.tmp-`` file that a later
  eviction removes.
* **one download per file**: a downloader holds an fcntl lock (one of 256 lock files, by hash of the path) and
  looks again once it has it, so processes that need the same shard at once download it once.
* **eviction**: least recently used first (a file's mtime is its last use: every :meth:`LocalMirror.get` touches
  it), down to 90 % of the bound, under one machine-wide lock. Only shard parts are evictable (the caller's
  ``evictable``); indices and map rasters are kept, since every reader of the cache needs them. A file used
  within the last ``grace_s`` seconds is never evicted, so a reader that has just been handed a path opens it;
  a file another process already has open may go (unlinking leaves its open descriptor valid on POSIX).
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

from lyftprep.errors import CatalogError

DEFAULT_BYTES = 32 * 2**30  # LYFTPREP_LOCAL_CACHE_BYTES overrides
DEFAULT_GRACE_S = 120.0  # LYFTPREP_LOCAL_CACHE_GRACE_S overrides
LOW_WATER = 0.9
TMP = ".tmp-"
LOCKS = ".locks"
STALE_TMP_S = 3600.0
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
        folder, name = os.path.split(path)
        os.makedirs(folder, exist_ok=True)
        return os.path.join(folder, f"{TMP}{uuid.uuid4().hex[:10]}-{name}")

    def get(self, path: str, download: Callable[[str], None], evictable: bool = True) -> str:
        """``path`` (inside this mirror), downloaded first by ``download(tmp)`` when absent. ``download`` writes
        the file at ``tmp`` and raises when what arrived is wrong (the temporary file is then removed)."""
        if self.touch(path):
            return path
        with self.locked_path(path):
            if self.touch(path):  # another process fetched it while this one waited
                return path
            tmp = self.temp_path(path)
            try:
                download(tmp)
                os.replace(tmp, path)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(tmp)
        if evictable:
            self.evict(keep=path)
        return path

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
        from lyftprep.cache.layout import is_shard_part

        now = time.time()
        with self._locked("evict"):
            total, candidates = 0, []
            for entry, rel in self.entries():
                name = os.path.basename(entry.path)
                if name.startswith(TMP) and now - entry.used > STALE_TMP_S:  # a download killed long ago
                    with contextlib.suppress(FileNotFoundError):
                        os.remove(entry.path)
                    continue
                total += entry.size
                if entry.path != keep and not name.startswith(TMP) and is_shard_part(rel):
                    candidates.append(entry)
            if total <= self.max_bytes:
                return 0
            removed = 0
            for entry in sorted(candidates, key=lambda e: e.used):
                if total <= self.max_bytes * LOW_WATER:
                    break
                if now - entry.used < self.grace_s:
                    break  # everything after it is more recent still
                with contextlib.suppress(FileNotFoundError):
                    os.remove(entry.path)
                    total -= entry.size
                    removed += entry.size
            return removed
