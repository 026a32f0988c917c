"""Local paths and fsspec URLs alike: what a cache's inputs (maps, metadata) and files are read and hashed through.

A leaf module (no other lyftprep import), so that the storages, the manifests and the folder outputs can all
use it without importing each other.
"""

from __future__ import annotations

import hashlib
import os


def is_url(path: str) -> bool:
    """An fsspec URL other than ``file://`` (those are local paths)."""
    return "://" in str(path) and not str(path).startswith("file://")


def read_path_bytes(path: str | os.PathLike[str]) -> bytes:
    """The bytes of a local file or an fsspec URL (the maps and metadata a remote cache holds)."""
    path = str(path)
    if is_url(path):
        import fsspec

        with fsspec.open(path, "rb") as fh:
            return fh.read()
    with open(path.removeprefix("file://"), "rb") as fh:
        return fh.read()


def sha256_path(path: str | os.PathLike[str]) -> str:
    """sha256 of a local file or an fsspec URL, streamed."""
    path = str(path)
    h = hashlib.sha256()
    if is_url(path):
        import fsspec

        opener = fsspec.open(path, "rb")
    else:
        opener = open(path.removeprefix("file://"), "rb")
    with opener as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
