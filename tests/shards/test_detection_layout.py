"""A cache whose detection-noise setting was built under the detections group's previous layout (v1: raw slots
of the changed blocks) is refused with the command that rebuilds it, and that command's build reads again."""

from __future__ import annotations

import dataclasses
import shlex

import pytest

from lyftprep.catalog import Catalog
from lyftprep.cli import main
from lyftprep.errors import CacheError
from lyftprep.pipeline import dag, index
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.schemas.shards import DETECTION, GROUP_VERSIONS
from lyftprep.shards.samples import SampleReader
from tests.pipeline.conftest import write_catalog


def test_a_cache_of_the_older_detections_layout_is_refused_and_rebuilt(tmp_path, monkeypatch):
    source = {"syn": {"synthetic": {"scenes": 1, "seed": 0, "frames": 24}}}
    path = write_catalog(tmp_path / "catalog.yaml", source, ["none", "drop-p0.1"])
    old = {**GROUP_VERSIONS, "detections": DETECTION.version - 1}
    with monkeypatch.context() as m:  # this build as the previous layout wrote it: its versions, its stage's
        m.setattr(index, "GROUP_VERSIONS", old)
        m.setattr(dag, "GROUP_VERSIONS", old)
        stage = dag.STAGE["identity"]
        m.setitem(dag.STAGE, "identity", dataclasses.replace(stage, version=stage.version - 1_000_000))
        assert run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None).failures == []
    with pytest.raises(CacheError, match=r"another shard layout.*run `lyftprep build --catalog") as err:
        SampleReader(Catalog.open(path), source="syn", noise="drop-p0.1", inputs="trackfree", compact=True)
    fix = str(err.value).split("run `", 1)[1].split("`", 1)[0]
    assert shlex.split(fix)[:2] == ["lyftprep", "build"]
    assert main([*shlex.split(fix)[1:], "--workers", "0", "--no-progress"]) == 0
    reader = SampleReader(Catalog.open(path), source="syn", noise="drop-p0.1", inputs="trackfree", compact=True)
    assert len(reader) > 0 and reader[0]["label_blocks"].shape[1:] == (16, 16)
