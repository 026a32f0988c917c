"""The one place that picks a cache root's storage: a local or shared-filesystem folder, or an fsspec URL.

Kept apart from both storages so that neither imports the other (the remote one, and fsspec with it, is
imported only for a URL).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lyftprep.cache.fs import CacheFS, LocalCacheFS
from lyftprep.cache.paths import is_url


def open_cache_fs(
    root: str,
    storage_options: Mapping[str, Any] | None = None,
    local_cache: str | None = None,
    local_cache_bytes: int | None = None,
) -> CacheFS:
    """The storage of a cache root: a local or shared-filesystem path (or ``file://``), or any fsspec URL, whose
    credentials and endpoint come from ``storage_options`` or the environment (fsspec's way, e.g.
    ``AWS_ENDPOINT_URL``); ``local_cache`` is where a remote cache's readers keep their local copies."""
    if is_url(root):
        from lyftprep.cache.remote import RemoteCacheFS

        return RemoteCacheFS(root, storage_options, local_cache, local_cache_bytes)
    return LocalCacheFS(root.removeprefix("file://"))
