"""Folder outputs (the map raster, the embedded synthetic inputs) on a filesystem: staged, then renamed into place.

A folder is written into a fresh staging folder next to its final place, gets ``MANIFEST.json`` (fingerprint, row
counts, every file's size and sha256: :func:`lyftprep.cache.manifest.write_folder_manifest`) last, then is renamed
into place (an object store uploads the files, then
the manifest: :mod:`lyftprep.cache.remote`). A folder without a manifest,
or whose manifest does not match its files, is never treated as complete; a killed build leaves at most a
staging folder, which the next build removes.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from lyftprep.cache.layout import FOLDER_MANIFEST

MANIFEST = FOLDER_MANIFEST
STAGING_PREFIX = ".staging-"
RETIRED_PREFIX = ".retired-"


def staging_dir(final: str | os.PathLike[str]) -> str:
    """A fresh, empty folder beside ``final`` to write a stage's output into."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f"{STAGING_PREFIX}{final.name}-{uuid.uuid4().hex[:10]}"
    tmp.mkdir()
    return str(tmp)


def publish(tmp: str, final: str | os.PathLike[str]) -> None:
    """Move a staged folder (with its manifest) into place, replacing an older version."""
    final = Path(final)
    if not (Path(tmp) / MANIFEST).is_file():
        raise RuntimeError(f"refusing to publish {tmp}: no {MANIFEST}")
    retired = None
    if final.exists():
        retired = final.parent / f"{RETIRED_PREFIX}{final.name}-{uuid.uuid4().hex[:10]}"
        os.rename(final, retired)
    os.rename(tmp, final)
    if retired is not None:
        shutil.rmtree(retired, ignore_errors=True)


def clean_staging(root: str | os.PathLike[str]) -> int:
    """Remove leftover staging/retired folders under ``root`` (a killed build's); returns how many."""
    n = 0
    root = Path(root)
    if not root.exists():
        return 0
    for dirpath, dirnames, _ in os.walk(root):
        for d in list(dirnames):
            if d.startswith((STAGING_PREFIX, RETIRED_PREFIX)):
                shutil.rmtree(os.path.join(dirpath, d), ignore_errors=True)
                dirnames.remove(d)
                n += 1
    return n
