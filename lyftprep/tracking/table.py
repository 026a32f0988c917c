"""The tracks table of one scene under one noise setting (``schemas.shards.TRACKS``; layout in ``TRACKS.md``).

Pure conversions between :class:`Identities` and the table's columns, so the pipeline writes exactly what the
schema declares and the report can score cached tables without recomputing the identities.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from lyftprep.errors import CacheError, location
from lyftprep.scene import Scene
from lyftprep.schemas.shards import TRACKS
from lyftprep.tracking.settings import Identities

TRACKS_SCHEMA = TRACKS.polars_schema()


def tracks_frame(scene: Scene, identities: Identities, store_index: int = 0) -> pl.DataFrame:
    """One row per agent row of ``scene`` (in row order, so sorted by ``agent_row``); ``store_index``: the
    scene's store in its source."""
    n = scene.n_agents
    if identities.track_id.shape != (n,) or identities.confirmed.shape != (n,):
        raise ValueError(f"identities for {identities.track_id.shape[0]} rows, scene has {n}")
    return pl.DataFrame(
        {
            "store_index": np.full(n, store_index, dtype=np.int16),
            "scene_index": np.full(n, scene.scene_index, dtype=np.int32),
            "frame_index": scene.agent_frame.astype(np.int32),
            "agent_row": scene.agent_row0 + np.arange(n, dtype=np.int64),
            "track_id_true": np.asarray(scene.track_id, dtype=np.int64),
            "track_id": np.asarray(identities.track_id, dtype=np.int64),
            "confirmed": np.asarray(identities.confirmed, dtype=bool),
        },
        schema=TRACKS_SCHEMA,
    )


def identities_from_frame(scene: Scene, tracks: pl.DataFrame) -> Identities:
    """The identities of ``scene``'s rows from a tracks table (any row order; other scenes' rows ignored)."""
    part = tracks.filter(pl.col("scene_index") == scene.scene_index)
    rows = part["agent_row"].to_numpy() - scene.agent_row0
    n = scene.n_agents
    if rows.shape[0] != n or not np.array_equal(np.sort(rows), np.arange(n)):
        raise CacheError(
            location(array="tracks", scene=scene.scene_index),
            f"the tracks table holds {rows.shape[0]} rows for this scene, not its {n} agent rows once each",
        )
    track_id = np.empty(n, dtype=np.int64)
    confirmed = np.empty(n, dtype=bool)
    track_id[rows] = part["track_id"].to_numpy()
    confirmed[rows] = part["confirmed"].to_numpy()
    return Identities(track_id=track_id, confirmed=confirmed, stats={})
