"""Storage of a cache root: keys (``/``-separated relative paths) to files, with atomic commits.

The protocol every stage output follows, whatever the storage: write each data file under a name that carries
the output's fingerprint, then write the manifest that names those files (their sizes and sha256) last. A
reader trusts a file only through a manifest whose fingerprint it expects, so nothing needs an atomic folder
rename, and a killed build leaves at most files that no manifest names. On a local or shared filesystem a
file is written to a temporary name beside its final one, flushed and renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator

TMP_PREFIX = ".tmp-"


class LocalCacheFS:
    """A cache root on a local or shared filesystem."""

    def __init__(self, root: str, fsync: bool = True) -> None:
        self.root = os.path.abspath(root)
        self.fsync = fsync

    def __repr__(self) -> str:
        return f"LocalCacheFS({self.root!r})"

    def path(self, key: str) -> str:
        """The local path of ``key`` (what readers open)."""
        return os.path.join(self.root, *key.split("/")) if key else self.root

    # ---- writing ------------------------------------------------------------------------------------------
    def staging_path(self, key: str) -> str:
        """A fresh local path to write ``key``'s content to before :meth:`commit` (beside the final file)."""
        final = self.path(key)
        folder, name = os.path.split(final)
        os.makedirs(folder, exist_ok=True)
        return os.path.join(folder, f"{TMP_PREFIX}{uuid.uuid4().hex[:10]}-{name}")

    def commit(self, staging: str, key: str) -> None:
        """Make the staged file ``key`` (durably, when ``fsync``)."""
        if self.fsync:
            fd = os.open(staging, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(staging, self.path(key))

    def write_bytes(self, key: str, data: bytes) -> None:
        staging = self.staging_path(key)
        with open(staging, "wb") as fh:
            fh.write(data)
        self.commit(staging, key)

    def write_json(self, key: str, obj: object) -> None:
        self.write_bytes(key, json.dumps(obj, indent=1, sort_keys=True).encode())

    def append_line(self, key: str, line: str) -> None:
        os.makedirs(os.path.dirname(self.path(key)), exist_ok=True)
        with open(self.path(key), "a") as fh:
            fh.write(line.rstrip("\n") + "\n")

    # ---- reading ------------------------------------------------------------------------------------------
    def read_bytes(self, key: str) -> bytes | None:
        try:
            with open(self.path(key), "rb") as fh:
                return fh.read()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def read_json(self, key: str) -> dict | None:
        """The JSON object at ``key``, or None when it is missing or unreadable."""
        raw = self.read_bytes(key)
        if raw is None:
            return None
        try:
            obj = json.loads(raw)
        except ValueError:
            return None
        return obj if isinstance(obj, dict) else None

    def exists(self, key: str) -> bool:
        return os.path.exists(self.path(key))

    def size(self, key: str) -> int | None:
        try:
            return os.stat(self.path(key)).st_size
        except OSError:
            return None

    def listdir(self, prefix: str) -> dict[str, int]:
        """{name: bytes} of the files directly under the folder ``prefix`` (one listing, no per-file request)."""
        out = {}
        try:
            with os.scandir(self.path(prefix)) as it:
                for entry in it:
                    if entry.is_file(follow_symlinks=False):
                        out[entry.name] = entry.stat(follow_symlinks=False).st_size
        except (FileNotFoundError, NotADirectoryError):
            pass
        return out

    def subfolders(self, prefix: str) -> list[str]:
        try:
            with os.scandir(self.path(prefix)) as it:
                return sorted(e.name for e in it if e.is_dir(follow_symlinks=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def walk(self, prefix: str = "") -> Iterator[tuple[str, int]]:
        """(key, bytes) of every file under ``prefix``."""
        base = self.path(prefix)
        for dirpath, _, names in os.walk(base):
            rel = os.path.relpath(dirpath, self.root).replace(os.sep, "/")
            for n in names:
                p = os.path.join(dirpath, n)
                with contextlib.suppress(OSError):
                    yield (n if rel == "." else f"{rel}/{n}"), os.lstat(p).st_size

    # ---- removing -----------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.remove(self.path(key))

    def delete_tree(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)


def open_cache_fs(root: str) -> LocalCacheFS:
    """The storage of a cache root (a local or shared-filesystem path)."""
    return LocalCacheFS(root.removeprefix("file://"))
