"""Exceptions that name what is at fault.

Every error a user can cause by giving bad input is a :class:`BadInputError` (CLI exit code 2). Its message
names the file, array, scene or frame at fault, so nobody has to read a traceback from deep inside zarr.
"""

from __future__ import annotations


class LyftprepError(Exception):
    """Base class of lyftprep's own errors (CLI exit code 1)."""

    exit_code = 1


class BadInputError(LyftprepError):
    """Bad input (a store, a map, a meta file, a catalog, a query): CLI exit code 2.

    ``where`` is the location in words (``store 'x.zarr', array 'agents', scene 3, frame 17``), kept apart
    from the ``problem`` so tests and callers can check both.
    """

    exit_code = 2

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}")


class StoreError(BadInputError):
    """A malformed l5kit-format zarr store."""


class SceneError(StoreError):
    """One scene whose values make no sense (a non-positive extent, time not moving forward, a track id twice in
    a frame, too few frames for a sample, ...): a build quarantines it (leaves it out and records it) unless
    strict; ``lyftprep inspect`` reports every one. Problems of the store's structure (intervals, dtypes, chunks)
    are plain :class:`StoreError` s: no scene can be trusted then."""

    def __init__(
        self,
        store: str,
        scene: int,
        problem: str,
        array: str = "scenes",
        frame: int | None = None,
        row: int | None = None,
    ) -> None:
        self.store, self.scene, self.array, self.frame, self.row = store, int(scene), array, frame, row
        super().__init__(location(store=store, array=array, scene=scene, frame=frame, row=row), problem)

    def record(self) -> dict:
        """The quarantine record of this scene (ledger, BUILD.json, index.json)."""
        return {
            "store": self.store,
            "scene": self.scene,
            "array": self.array,
            "frame": self.frame,
            "row": self.row,
            "reason": self.problem,
        }


class MapError(BadInputError):
    """A malformed semantic map (``semantic_map.pb``) or ``meta.json``."""


class CatalogError(BadInputError):
    """A malformed ``catalog.yaml``, unknown source/noise setting, or a bad query."""


class CacheError(BadInputError):
    """A cache file that is missing, unreadable or does not match its manifest."""


class BuildError(LyftprepError):
    """A build that could not finish (the failure ledger names the scenes)."""


class LockLost(BuildError):
    """The build's cache lock was taken over by another build: it must publish nothing more."""


def location(
    store: str | None = None,
    array: str | None = None,
    scene: int | None = None,
    frame: int | None = None,
    row: int | None = None,
) -> str:
    """``store 'a.zarr', array 'agents', scene 3, frame 17`` from whatever parts are known."""
    parts = []
    if store is not None:
        parts.append(f"store '{store}'")
    if array is not None:
        parts.append(f"array '{array}'")
    if scene is not None:
        parts.append(f"scene {scene}")
    if frame is not None:
        parts.append(f"frame {frame}")
    if row is not None:
        parts.append(f"row {row}")
    return ", ".join(parts) if parts else "input"
