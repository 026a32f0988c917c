"""The cache's build lock: one build writes a cache at a time; a second waits, saying who holds it.

On a local or shared filesystem it is an fcntl lock on ``<cache>/.lock`` (released by the kernel when the holder
dies); on an object store, lock objects created with a conditional put and renewed while the build runs
(:mod:`lyftprep.cache.objlock`). Either way the context manager yields a handle whose ``check()`` raises
:class:`~lyftprep.errors.LockLost` when the lock was lost, and whose ``token()`` is what a worker process needs
to check the same (``token.verify(fs)``: one small read, a file or the lock objects). The build checks before
every publish (each manifest, BUILD.json, the ledger: ``CacheFS.publish_guard``), so a build whose lock was taken
over stops at its next publish.

Each acquisition writes a fresh owner id into the lock file (line 2, under the holder's "pid N on HOST"). The
kernel's lock cannot be lost, but the file can be replaced: removed by hand or by a tidy-up, or on a shared
filesystem whose fcntl locks do not reach every machine, where a second build then locks a new file. The owner
id in the file is what a check compares.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

from lyftprep.cache.layout import LOCK
from lyftprep.errors import BuildError, LockLost


class LockStorage(Protocol):
    """What a lock check reads of a cache's storage (:class:`~lyftprep.cache.fs.CacheFS` has it)."""

    root: str

    def path(self, key: str) -> str: ...
    def read_bytes(self, key: str) -> bytes | None: ...


def _parse(text: str) -> tuple[str, str | None]:
    """(holder, owner id) of a lock file's content."""
    lines = text.strip().splitlines()
    holder = lines[0].strip() if lines and lines[0].strip() else "another process"
    owner = lines[1].strip().removeprefix("owner ") if len(lines) > 1 else None
    return holder, owner


@dataclass(frozen=True)
class FileLockToken:
    """What a process needs to check that the build still holds a filesystem cache's lock (picklable)."""

    owner: str

    def verify(self, fs: LockStorage) -> None:
        """Raise :class:`LockLost` unless the lock file still carries this build's owner id."""
        _verify(self.owner, fs.read_bytes(LOCK), fs.path(LOCK), fs.root)


def _verify(owner: str, raw: bytes | None, path: str, root: str) -> None:
    if raw is None:
        why = f"the lock file {path} was removed"
    else:
        holder, found = _parse(raw.decode(errors="replace"))
        if found == owner:
            return
        why = f"the lock file {path} now names {holder}"
    raise LockLost(f"lost the cache lock of {root} ({why}): this build publishes nothing more; rerun it")


class HeldLock:
    """A lock held for as long as the kernel keeps the descriptor, checked against the lock file's owner id."""

    def __init__(self, root: str, owner: str) -> None:
        self.root, self.owner = root, owner

    def token(self) -> FileLockToken:
        return FileLockToken(self.owner)

    def check(self) -> None:
        """Raise :class:`LockLost` when the lock file was replaced (another build may be writing)."""
        path = os.path.join(self.root, LOCK)
        try:
            with open(path, "rb") as fh:
                raw: bytes | None = fh.read()
        except FileNotFoundError:
            raw = None
        _verify(self.owner, raw, path, self.root)


def _holder(fh) -> str:
    fh.seek(0)
    return _parse(fh.read())[0]


@contextlib.contextmanager
def file_lock(
    root: str, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True
) -> Iterator[HeldLock]:
    """Exclusive fcntl lock on a local cache root. ``wait=False`` refuses at once when another process holds it."""
    os.makedirs(root, exist_ok=True)
    path = os.path.join(root, LOCK)
    fh = open(path, "a+")  # held for the whole build
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fh)
            if not wait:
                raise BuildError(
                    f"the cache {root} is locked by {holder} (a build is running): try again when it has finished"
                ) from None
            log(f"waiting for the cache lock held by {holder} ({path})")
            start = time.monotonic()
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if timeout_s is not None and time.monotonic() - start > timeout_s:
                        raise BuildError(
                            f"the cache {root} is locked by {holder}: wait for that build to finish"
                        ) from None
                    time.sleep(0.2)
        owner = uuid.uuid4().hex
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}\nowner {owner}\n")
        fh.flush()
        yield HeldLock(root, owner)
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def cache_lock(cache, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True):
    """The build lock of ``cache``: a :class:`~lyftprep.cache.fs.CacheFS`, or a local root path."""
    if isinstance(cache, str | os.PathLike):
        return file_lock(str(cache), log, timeout_s, wait)
    return cache.lock(log, timeout_s, wait)
