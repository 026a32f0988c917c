"""A detection-noise setting's stored agent history (what the track-free and hybrid readers load instead of
computing the window index) is the window index's, for settings that miss, add, move and delay boxes and a
composition with the tracker; and the two readers give the same history."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.catalog import Catalog
from lyftprep.features.index_deltas import from_deltas
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.schemas.shards import AGENT_INT_COLUMNS
from lyftprep.shards.samples import SampleReader
from tests.pipeline.conftest import write_catalog

SETTINGS = ("drop-p0.1", "fp-r1", "jitter-0.3m", "latency-2f", "drop-p0.1+jitter-0.3m+tracker-lyft-10hz")
_I_ROW, _I_TRACK = AGENT_INT_COLUMNS.index("agent_row"), AGENT_INT_COLUMNS.index("track_id")


@pytest.fixture(scope="module")
def catalog(tmp_path_factory) -> Catalog:
    tmp = tmp_path_factory.mktemp("detection-history")
    source = {"syn": {"synthetic": {"scenes": 2, "seed": 3, "frames": 40}}}
    path = write_catalog(tmp / "catalog.yaml", source, ["none", *SETTINGS])
    assert run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None).failures == []
    return Catalog.open(path)


@pytest.mark.parametrize("name", SETTINGS)
def test_the_stored_history_is_the_window_indexs(catalog, name):
    reader = SampleReader(catalog, source="syn", noise=name, inputs="trackbased", compact=True)
    free = SampleReader(catalog, source="syn", noise=name, inputs="trackfree", compact=True)
    checked = 0
    for i in range(len(reader)):
        rec = reader._records[reader.sample_id(i)]
        arrays, ident = reader._read_arrays(rec)
        a = int(rec["n_agents"])
        ids = arrays["agent_ids"][:a]
        wfb = reader.world_from_bev(reader.sample_id(i))
        window, _ = reader._detection_table(rec).sample(
            int(rec["scene_index"]), int(rec["frame_index"]), catalog.config.features, ids[:, _I_ROW],
            ids[:, _I_TRACK], np.linalg.inv(wfb))  # fmt: skip
        stored = from_deltas(ident["history_index"], 1)[:a]
        np.testing.assert_array_equal(stored, window.history_index, err_msg=f"{name}, sample {i}")
        checked += int((stored >= 0).sum())
        a_tb, a_tf = reader[i], free[i]
        np.testing.assert_array_equal(a_tb["history"], a_tf["history"])
        np.testing.assert_array_equal(a_tb["history_avail"], a_tf["history_avail"])
    assert checked > 100
