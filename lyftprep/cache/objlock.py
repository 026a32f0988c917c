"""The build lock on an object store: lock objects created with a conditional put, with an expiry and a heartbeat.

An object store has no fcntl and no atomic rename, but it can create an object only if it does not exist yet
(S3's ``If-None-Match: *``, fsspec's ``pipe_file(mode="create")``). The lock is a sequence of *generations*,
``.locks/<n>.json``, each a small JSON record (owner, who, expiry). The holder is the creator of the highest
generation while that record is neither expired nor released:

* **acquire**: list ``.locks/``; if the highest record is live, wait (or refuse); else create generation
  ``top + 1`` conditionally. Exactly one of several contenders can create it; the winner lists again to
  confirm nobody went higher meanwhile, then deletes the older generations.
* **renew** (a heartbeat thread, every third of the TTL): list, check the own generation is still the highest,
  and rewrite its record with a later expiry. A build whose renewals stopped (a SIGKILL, a dead machine) is
  taken over once its record expires: the next build creates the next generation.
* **release**: rewrite the own record as released (the highest generation is never deleted, so a generation
  number is never reused).

A build that finds it has been taken over (it was paused for longer than the TTL) marks the lock lost. Before
every publish (each shard manifest a worker writes, every BUILD.json save, each index) the publisher verifies
the lock with :class:`ObjectLockToken` (two small requests: list ``.locks/``, read its own record): its
generation must still be the highest and its record its own and not released, else
:class:`~lyftprep.errors.LockLost` stops the build. What is left is a takeover landing between that check and the
manifest's PUT: a window of a request or two, not the length of a build. Expiries are wall-clock times, so the
machines' clocks must agree to better than the TTL minus the renewal interval (40 s by default).

A storage that ignores the create condition (checked once per acquire with a probe object) cannot queue builds
safely: there a second build is refused with a message while a live lock exists.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

from lyftprep.cache.layout import LOCKS
from lyftprep.errors import BuildError, LockLost

DEFAULT_TTL_S = 60.0  # LYFTPREP_LOCK_TTL_S overrides
POLL_S = 1.0
_GENERATION = re.compile(r"^(\d{12})\.json$")


@dataclass
class LockRecord:
    owner: str  # a fresh id per acquisition
    holder: str  # "pid N on HOST", for messages
    expires: float  # wall-clock seconds
    released: bool = False

    def to_bytes(self) -> bytes:
        return json.dumps(asdict(self), sort_keys=True).encode()

    @classmethod
    def from_bytes(cls, raw: bytes | None) -> LockRecord | None:
        try:
            doc = json.loads(raw) if raw is not None else None
            return cls(str(doc["owner"]), str(doc["holder"]), float(doc["expires"]), bool(doc.get("released")))
        except (ValueError, TypeError, KeyError):
            return None

    def live(self, now: float) -> bool:
        return not self.released and self.expires > now


def _generations(fs) -> list[int]:
    return sorted(int(m.group(1)) for n in fs.listdir(LOCKS) if (m := _GENERATION.match(n)))


def _key(generation: int) -> str:
    return f"{LOCKS}/{generation:012d}.json"


@dataclass(frozen=True)
class ObjectLockToken:
    """What a process needs to check that the build still holds an object store's lock (picklable)."""

    generation: int
    owner: str

    def verify(self, fs) -> None:
        """Raise :class:`LockLost` unless this build's generation is the highest and its record still its own."""
        gens = _generations(fs)
        if gens and gens[-1] == self.generation:
            record = LockRecord.from_bytes(fs.read_bytes(_key(self.generation)))
            if record is not None and record.owner == self.owner and not record.released:
                return
            why = "its lock record was replaced or released"
        else:
            top = LockRecord.from_bytes(fs.read_bytes(_key(gens[-1]))) if gens else None
            why = f"taken over by {top.holder if top else 'another build'} after it expired"
        raise LockLost(f"lost the cache lock of {fs.root} ({why}): this build publishes nothing more; rerun it")


def lock_ttl_s() -> float:
    return float(os.environ.get("LYFTPREP_LOCK_TTL_S", DEFAULT_TTL_S))


class ObjectLock:
    """One build's hold on a remote cache's lock (``fs`` is a :class:`~lyftprep.cache.remote.RemoteCacheFS`)."""

    def __init__(self, fs, ttl_s: float | None = None, clock: Callable[[], float] = time.time) -> None:
        self.fs = fs
        self.ttl_s = float(ttl_s if ttl_s is not None else lock_ttl_s())
        self.clock = clock
        self.owner = uuid.uuid4().hex
        self.holder = f"pid {os.getpid()} on {socket.gethostname()}"
        self.generation: int | None = None
        self.took_over: LockRecord | None = None  # the expired record this acquisition replaced
        self.lost: str | None = None
        self._conditional: bool | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- the objects ----------------------------------------------------------------------------------------
    @staticmethod
    def key(generation: int) -> str:
        return _key(generation)

    def generations(self) -> list[int]:
        return _generations(self.fs)

    def record(self, generation: int) -> LockRecord | None:
        return LockRecord.from_bytes(self.fs.read_bytes(self.key(generation)))

    def conditional_puts(self) -> bool:
        """Does the storage refuse to create an object that exists? (A probe: create one object twice.)"""
        if self._conditional is None:
            probe = f"{LOCKS}/probe-{uuid.uuid4().hex}"
            try:
                self._conditional = self.fs.create(probe, b"1") and not self.fs.create(probe, b"2")
            except NotImplementedError:
                self._conditional = False
            finally:
                self.fs.delete(probe)
        return self._conditional

    def _mine(self) -> LockRecord:
        return LockRecord(self.owner, self.holder, self.clock() + self.ttl_s)

    # ---- acquiring ------------------------------------------------------------------------------------------
    def try_acquire(self) -> LockRecord | None:
        """One attempt: None when the lock is now ours, else the live record of its holder (a record with
        ``owner == ''`` means "lost a race, try again at once")."""
        gens = self.generations()
        top = gens[-1] if gens else -1
        current = self.record(top) if top >= 0 else None
        if current is not None and current.live(self.clock()):
            return current
        nxt = top + 1
        if self.conditional_puts():
            if not self.fs.create(self.key(nxt), self._mine().to_bytes()):
                return LockRecord("", "", 0.0)  # another build created it first
        else:
            self.fs.write_bytes(self.key(nxt), self._mine().to_bytes())
        gens = self.generations()
        confirmed = self.record(nxt)
        if not gens or gens[-1] != nxt or confirmed is None or confirmed.owner != self.owner:
            return LockRecord("", "", 0.0)  # someone went higher (or, without conditional puts, overwrote it)
        self.generation = nxt
        self.took_over = current if current is not None and not current.released else None
        for g in gens[:-1]:
            self.fs.delete(self.key(g))
        return None

    def acquire(self, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True) -> None:
        start = time.monotonic()
        told = False
        while True:
            holder = self.try_acquire()
            if holder is None:
                if self.took_over is not None:
                    log(f"took over the cache lock of {self.took_over.holder}: it expired without being renewed")
                self._start_heartbeat(log)
                return
            if not holder.owner:
                continue
            left = max(0.0, holder.expires - self.clock())
            where = f"the cache {self.fs.root} is locked by {holder.holder} (a build is running"
            if not self.conditional_puts():
                raise BuildError(
                    f"{where}; its lock expires in {left:.0f} s unless renewed): this storage cannot do conditional "
                    "writes, so a second build is refused rather than queued; try again when that build has finished"
                )
            if not wait:
                raise BuildError(f"{where}): try again when it has finished")
            if not told:
                log(f"waiting for the cache lock held by {holder.holder} ({self.fs.path(LOCKS)}; it expires in "
                    f"{left:.0f} s unless renewed)")  # fmt: skip
                told = True
            if timeout_s is not None and time.monotonic() - start > timeout_s:
                raise BuildError(f"{where}): wait for that build to finish")
            time.sleep(min(POLL_S, max(left, 0.05)))

    # ---- holding --------------------------------------------------------------------------------------------
    def renew(self) -> bool:
        """Extend the expiry; False (and ``lost`` set) when another build holds a higher generation."""
        if self.generation is None or self.lost:
            return False
        gens = self.generations()
        if not gens or gens[-1] != self.generation:
            top = self.record(gens[-1]) if gens else None
            self.lost = f"taken over by {top.holder if top else 'another build'} after it expired"
            return False
        self.fs.write_bytes(self.key(self.generation), self._mine().to_bytes())
        return True

    def _start_heartbeat(self, log: Callable[[str], None]) -> None:
        def beat() -> None:
            while not self._stop.wait(self.ttl_s / 3):
                try:
                    if not self.renew():
                        log(f"lost the cache lock of {self.fs.root}: {self.lost}")
                        return
                except Exception as exc:  # a network blip: the next beat tries again before the expiry
                    log(f"could not renew the cache lock ({type(exc).__name__}: {exc}); retrying")

        self._thread = threading.Thread(target=beat, name="lyftprep-lock-heartbeat", daemon=True)
        self._thread.start()

    def token(self) -> ObjectLockToken:
        if self.generation is None:
            raise BuildError(f"the cache lock of {self.fs.root} is not held")
        return ObjectLockToken(self.generation, self.owner)

    def check(self) -> None:
        """Raise :class:`LockLost` when the lock was lost (the heartbeat found it, or the lock objects say so):
        the build must not publish anything more."""
        if self.lost:
            raise LockLost(f"lost the cache lock of {self.fs.root} ({self.lost}); rerun the build")
        try:
            self.token().verify(self.fs)
        except LockLost:
            self.lost = "taken over: the lock objects say so"
            raise

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        if self.generation is not None and not self.lost:
            with contextlib.suppress(Exception):
                done = LockRecord(self.owner, self.holder, self.clock(), released=True)
                self.fs.write_bytes(self.key(self.generation), done.to_bytes())
        self.generation = None


@contextlib.contextmanager
def object_lock(
    fs, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True
) -> Iterator[ObjectLock]:
    lock = ObjectLock(fs)
    lock.acquire(log, timeout_s, wait)
    try:
        yield lock
    finally:
        lock.release()
