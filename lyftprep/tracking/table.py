"""The tracks table of one scene under one noise setting (``schemas.shards.TRACKS``; layout in ``TRACKS.md``).

Pure conversions between :class:`Identities` and the table's columns, so the pipeline writes exactly what the
schema declares and the report can score cached tables without recomputing the identities. On disk the table is
two: the dataset's rows once per shard (``TRACK_ROWS``) and per setting only the rows where it differs from them
(``TRACKS_DIFF``): an identity-switch setting changes a handful of rows per scene, so storing its ids for every
row cost each setting as much as the dataset's own ids again. :func:`apply_tracks_diff` rebuilds the full table.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from lyftprep.errors import CacheError, location
from lyftprep.scene import Scene
from lyftprep.schemas.shards import TRACK_ROWS, TRACKS, TRACKS_DIFF
from lyftprep.tracking.settings import Identities

TRACKS_SCHEMA = TRACKS.polars_schema()
ROWS_SCHEMA = TRACK_ROWS.polars_schema()
DIFF_SCHEMA = TRACKS_DIFF.polars_schema()


def tracks_frame(scene: Scene, identities: Identities, store_index: int = 0) -> pl.DataFrame:
    """One row per agent row of ``scene`` (in row order, so sorted by ``agent_row``); ``store_index``: the
    scene's store in its source."""
    n = scene.n_agents
    if identities.track_id.shape != (n,) or identities.confirmed.shape != (n,):
        raise ValueError(f"identities for {identities.track_id.shape[0]} rows, scene has {n}")
    return track_rows_frame(scene, store_index).with_columns(
        pl.Series("track_id", np.asarray(identities.track_id, dtype=np.int64), dtype=pl.Int64),
        pl.Series("confirmed", np.asarray(identities.confirmed, dtype=bool), dtype=pl.Boolean),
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


def track_rows_frame(scene: Scene, store_index: int = 0) -> pl.DataFrame:
    """The dataset's rows of ``scene`` (``TRACK_ROWS``, in row order): what every setting's diff refers to."""
    n = scene.n_agents
    return pl.DataFrame(
        {
            "store_index": np.full(n, store_index, dtype=np.int16),
            "scene_index": np.full(n, scene.scene_index, dtype=np.int32),
            "frame_index": scene.agent_frame.astype(np.int32),
            "agent_row": scene.agent_row0 + np.arange(n, dtype=np.int64),
            "track_id_true": np.asarray(scene.track_id, dtype=np.int64),
        },
        schema=ROWS_SCHEMA,
    )


def tracks_diff(tracks: pl.DataFrame) -> pl.DataFrame:
    """The rows of a (one store's) tracks table that differ from the dataset's identities (``TRACKS_DIFF``):
    another id, or unconfirmed; in ``agent_row`` order."""
    changed = (pl.col("track_id") != pl.col("track_id_true")) | ~pl.col("confirmed")
    return tracks.filter(changed).select(TRACKS_DIFF.names).sort("agent_row").cast(DIFF_SCHEMA)


def apply_tracks_diff(rows: pl.DataFrame, diff: pl.DataFrame, what: str) -> pl.DataFrame:
    """The full tracks table (``TRACKS``) of one shard: its dataset ``rows`` with the setting's ``diff`` applied;
    ``what`` names the files in the error when the diff names a row the shard does not hold."""
    agent_row = rows["agent_row"].to_numpy()
    if agent_row.size > 1 and not bool(np.all(agent_row[1:] > agent_row[:-1])):
        raise CacheError(what, "its dataset rows are not in ascending agent_row order; rerun `lyftprep build`")
    changed = diff["agent_row"].to_numpy()
    pos = np.searchsorted(agent_row, changed)
    found = pos < agent_row.size
    found[found] = agent_row[pos[found]] == changed[found]
    if not bool(found.all()):
        raise CacheError(
            what, f"its diff names agent row {int(changed[~found][0])}, which the shard does not hold; rerun "
            "`lyftprep build`",
        )  # fmt: skip
    track_id = rows["track_id_true"].to_numpy().copy()
    confirmed = np.ones(agent_row.size, dtype=bool)
    track_id[pos] = diff["track_id"].to_numpy()
    confirmed[pos] = diff["confirmed"].to_numpy()
    return rows.with_columns(
        pl.Series("track_id", track_id, dtype=pl.Int64), pl.Series("confirmed", confirmed, dtype=pl.Boolean)
    ).select(TRACKS.names)
