"""Removing what interrupted builds left behind (run under the cache lock).

On a filesystem: staged (``.tmp-``) files no manifest names and staging folders of maps and inputs. On an object
store nothing is staged in the bucket (files are staged on local disk and uploaded under their final names), so
what a killed build leaves there are objects no manifest names yet: a rerun of the same catalog rewrites them
under the same names before writing their manifests, and ``lyftprep gc`` removes those of other fingerprints;
here only this machine's local staging folders of dead writers go.
"""

from __future__ import annotations

from lyftprep.cache.fs import CacheFS


def remove_leftovers(fs: CacheFS) -> int:
    """Delete what killed writers staged; returns how many files or folders went."""
    return fs.remove_staging_leftovers()
