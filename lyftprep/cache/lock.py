"""The cache's build lock: one build writes a cache at a time; a second waits, saying who holds it.

On a local or shared filesystem it is an fcntl lock on ``<cache>/.lock`` (released by the kernel when the holder
dies); on an object store, lock objects created with a conditional put and renewed while the build runs
(:mod:`lyftprep.cache.objlock`). Either way the context manager yields a handle whose ``check()`` raises when the
lock was lost (an object-store lock taken over after it expired), so the build stops before publishing.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Callable, Iterator

from lyftprep.cache.layout import LOCK
from lyftprep.errors import BuildError


class HeldLock:
    """A lock held for as long as the kernel keeps the descriptor: it cannot be lost."""

    def check(self) -> None:
        """Raise when the lock is no longer held (never, here)."""


def _holder(fh) -> str:
    fh.seek(0)
    return fh.read().strip() or "another process"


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
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}")
        fh.flush()
        yield HeldLock()
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def cache_lock(cache, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True):
    """The build lock of ``cache``: a :class:`~lyftprep.cache.fs.CacheFS`, or a local root path."""
    if isinstance(cache, str | os.PathLike):
        return file_lock(str(cache), log, timeout_s, wait)
    return cache.lock(log, timeout_s, wait)
