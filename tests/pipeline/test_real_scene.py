"""A catalog with the real Lyft sample (and synthetic map A) builds, and its index is l5kit's population."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from lyftprep.catalog import Catalog
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.shards.samples import SampleReader
from tests.conftest import GOLDEN
from tests.pipeline.conftest import real_source, write_catalog


@pytest.fixture(scope="module")
def real_catalog(real_sample_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("real")
    source = real_source(real_sample_dir)
    path = write_catalog(tmp / "catalog.yaml", {"real": source}, ["none", "idswitch-p0.2-N"], features={})
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == []
    return Catalog.open(path)


def test_agents_index_holds_l5kits_agentdataset_rows(real_catalog):
    g = np.load(GOLDEN / "l5kit_agent_samples.npz")
    agents = real_catalog.agents(source="real", noise="none")
    chosen = agents.filter(pl.col("l5kit_agent")).sort("agent_row")
    assert chosen.height == 1127
    np.testing.assert_array_equal(chosen["agent_row"].to_numpy(), np.sort(g["agent_row"]))
    by_row = dict(zip(g["agent_row"].tolist(), zip(g["frame_index"].tolist(), g["track_id"].tolist())))
    for row, frame, track in chosen.select("agent_row", "frame_index", "track_id").iter_rows():
        assert by_row[row] == (frame, track)
    assert real_catalog.samples(source="real").height == 246


def test_real_samples_read_back_like_the_features(real_catalog, real_scene):
    from lyftprep.features.samples import static_samples

    reader = SampleReader(real_catalog, source="real", noise="none", inputs="trackfree")
    sample = reader[100]
    expect = next(static_samples(real_scene, real_catalog.config.features, np.array([sample["frame_index"]])))
    np.testing.assert_array_equal(sample["agents_xy"], expect.xy)
    np.testing.assert_array_equal(sample["targets"], expect.targets)
    np.testing.assert_array_equal(sample["image"][3:] > 0, expect.labels > 0)
    rgb = sample["image"][:3]
    assert rgb.dtype == np.uint8 and (rgb != 255).any()  # the map A crop is drawn


def test_image_out_buffer_and_writable_arrays(real_catalog):
    for inputs in ("trackfree", "hybrid", "trackbased"):
        reader = SampleReader(real_catalog, source="real", noise="idswitch-p0.2-N", inputs=inputs)
        expect = reader[50]
        shape, dtype = reader.image_shape()
        buf = np.full(shape, 7, dtype=dtype)
        got = reader.read(50, image_out=buf)
        assert got["image"] is buf
        np.testing.assert_array_equal(buf, expect["image"])
        for key, value in got.items():
            if isinstance(value, np.ndarray):
                assert value.flags.writeable, (inputs, key)
    with pytest.raises(ValueError, match="image_out"):
        reader.read(0, image_out=np.zeros((3, 8, 8), dtype=np.float32))
