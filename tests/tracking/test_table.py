"""The tracks table: exactly the declared columns, a lossless round trip back to identities, and its stored form
(the dataset rows once, each setting as its differences) rebuilding it exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from lyftprep.errors import CacheError
from lyftprep.schemas.shards import TRACK_ROWS, TRACKS, TRACKS_DIFF
from lyftprep.tracking import NoiseSetting, assign_identities
from lyftprep.tracking.table import (
    apply_tracks_diff,
    identities_from_frame,
    track_rows_frame,
    tracks_diff,
    tracks_frame,
)
from tests.tracking.conftest import mixed_scene


def test_columns_match_the_declared_schema():
    scene = dataclasses.replace(mixed_scene(0), scene_index=4, agent_row0=1000, _cache={})
    df = tracks_frame(scene, assign_identities(scene, NoiseSetting.parse("tracker-lyft-10hz")))
    assert [(c, str(t)) for c, t in df.schema.items()] == [(c.name, c.dtype) for c in TRACKS.columns]
    assert df.height == scene.n_agents
    assert df["agent_row"].to_list() == list(range(1000, 1000 + scene.n_agents))
    assert df["agent_row"].is_sorted() and (df["scene_index"] == 4).all()
    np.testing.assert_array_equal(df["track_id_true"].to_numpy(), scene.track_id)


@pytest.mark.parametrize("name", ["none", "idswitch-p0.3-N", "tracker-nuscenes-verbatim"])
def test_round_trip(name):
    scenes = [dataclasses.replace(mixed_scene(s), scene_index=s, agent_row0=5000 * s, _cache={}) for s in range(2)]
    setting = NoiseSetting.parse(name)
    idents = [assign_identities(s, setting) for s in scenes]
    table = pl.concat([tracks_frame(s, i) for s, i in zip(scenes, idents)]).sample(fraction=1.0, shuffle=True, seed=1)
    for scene, ident in zip(scenes, idents):
        back = identities_from_frame(scene, table)
        np.testing.assert_array_equal(back.track_id, ident.track_id)
        np.testing.assert_array_equal(back.confirmed, ident.confirmed)
    with pytest.raises(CacheError, match="scene 0"):
        identities_from_frame(scenes[0], table.filter(pl.col("agent_row") != 3))


@pytest.mark.parametrize("name", ["none", "idswitch-p0.3-N", "tracker-nuscenes-verbatim"])
def test_the_stored_diff_rebuilds_the_full_table(name):
    scenes = [dataclasses.replace(mixed_scene(s), scene_index=s, agent_row0=5000 * s, _cache={}) for s in range(2)]
    setting = NoiseSetting.parse(name)
    full = pl.concat([tracks_frame(s, assign_identities(s, setting), store_index=1) for s in scenes])
    rows = pl.concat([track_rows_frame(s, store_index=1) for s in scenes])
    assert [(c, str(t)) for c, t in rows.schema.items()] == [(c.name, c.dtype) for c in TRACK_ROWS.columns]
    diff = tracks_diff(full)
    assert [(c, str(t)) for c, t in diff.schema.items()] == [(c.name, c.dtype) for c in TRACKS_DIFF.columns]
    changed = (full["track_id"] != full["track_id_true"]) | ~full["confirmed"]
    assert diff.height == int(changed.sum()) and diff["agent_row"].is_sorted()
    if name == "none":
        assert diff.height == 0
    elif name.startswith("idswitch"):
        assert 0 < diff.height < full.height // 2  # a switch setting stores only the rows it switched
    assert apply_tracks_diff(rows, diff, "shard").equals(full)
    assert apply_tracks_diff(rows, diff.sample(fraction=1.0, shuffle=True, seed=2), "shard").equals(full)


def test_a_diff_naming_a_row_the_shard_lacks_is_refused():
    scene = mixed_scene(0)
    rows = track_rows_frame(scene)
    diff = pl.DataFrame({"agent_row": [scene.n_agents + 7], "track_id": [1], "confirmed": [True]})
    with pytest.raises(CacheError, match=f"agent row {scene.n_agents + 7}.*lyftprep build"):
        apply_tracks_diff(rows, diff.cast(TRACKS_DIFF.polars_schema()), "tracks file 'x'")
