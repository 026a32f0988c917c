"""The cache's build lock: one build writes a cache at a time; a second waits, saying who holds it."""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Callable, Iterator

from lyftprep.cache.layout import LOCK
from lyftprep.errors import BuildError


def _holder(fh) -> str:
    fh.seek(0)
    return fh.read().strip() or "another process"


@contextlib.contextmanager
def cache_lock(
    root: str, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True
) -> Iterator[None]:
    """Exclusive lock on the cache root (fcntl: released by the kernel when the holder dies). ``wait=False``
    refuses at once when another process holds it."""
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
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()
