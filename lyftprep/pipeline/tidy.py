"""Removing what interrupted builds left behind: staged files no manifest names (run under the cache lock)."""

from __future__ import annotations

from lyftprep.cache import layout
from lyftprep.cache.fs import TMP_PREFIX, LocalCacheFS
from lyftprep.pipeline.publish import clean_staging


def remove_leftovers(fs: LocalCacheFS) -> int:
    """Delete every staged (``.tmp-``) file under the sources, and staging folders of maps and inputs."""
    n = 0
    for key, _ in list(fs.walk(layout.SOURCES)):
        if key.rsplit("/", 1)[-1].startswith(TMP_PREFIX):
            fs.delete(key)
            n += 1
    for prefix in (layout.MAPS, layout.INPUTS):
        n += clean_staging(fs.path(prefix))
    return n
