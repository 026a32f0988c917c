"""Fingerprints that see the code (issue 23): a library's recorded version or an edit of lyftprep's code that a
stage's bytes depend on rebuilds that stage, and only the stages that depend on it."""

from __future__ import annotations

from pathlib import Path

import pytest

from lyftprep import codestamp
from lyftprep.pipeline import dag
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.tracking.settings import NoiseSetting


def build(catalog: Path, **kw):
    return run_build(load_catalog(catalog), workers=0, progress=False, log=lambda *_: None, **kw)


@pytest.fixture
def versions(monkeypatch):
    """Pretend versions: ``versions["cv2"] = "9.9.9"`` changes what the fingerprints record for OpenCV."""
    real = codestamp.library_version
    fake: dict[str, str] = {}
    monkeypatch.setattr(codestamp, "library_version", lambda name: fake.get(name) or real(name))
    return fake


def test_a_new_opencv_rebuilds_the_rasterised_stage_and_nothing_else(small_catalog, versions):
    assert build(small_catalog).failures == []
    assert build(small_catalog).nothing_to_do
    versions["cv2"] = "99.0.0"
    r = build(small_catalog)
    assert r.ran == {"static": 3}, r.ran  # tracks and identity do not draw: not rebuilt
    assert r.indices_written[0] == "toy" and len(r.indices_written) == 4  # the settings' indices extend it
    assert build(small_catalog).nothing_to_do


def test_a_new_parquet_writer_rebuilds_every_parquet_output(small_catalog, versions):
    build(small_catalog)
    versions["polars"] = "0.0.1"
    r = build(small_catalog)
    assert r.ran == {"static": 3, "tracks": 9, "identity": 9}, r.ran


def test_numpy_counts_to_its_feature_release():
    real = codestamp.library_version("numpy")
    major, minor = real.split(".")[:2]
    assert codestamp.code_stamp("tracks")["libraries"]["numpy"] == f"{major}.{minor}"


def test_code_edits_count_docstrings_and_comments_do_not():
    base = 'def f(x):\n    """Doc."""\n    return x + 1  # one\n'
    assert codestamp.tree_text(base) == codestamp.tree_text('def f(x):\n    """Other."""\n\n    return (x + 1)\n')
    assert codestamp.tree_text(base) != codestamp.tree_text('def f(x):\n    """Doc."""\n    return x + 2\n')


def test_an_edit_of_a_module_changes_the_stages_that_import_it(monkeypatch):
    setting = NoiseSetting.parse("none")
    before = {s: codestamp.code_stamp(s)["code"] for s in codestamp.STAGE_CODE}
    tracks_fp = dag.tracks_fingerprint("scenes", setting)
    real = codestamp.module_text
    edited = "lyftprep.tracking.settings"
    monkeypatch.setattr(codestamp, "module_text", lambda n: real(n) + ("Pass()" if n == edited else ""))
    codestamp.code_digest.cache_clear()
    try:
        after = {s: codestamp.code_stamp(s)["code"] for s in codestamp.STAGE_CODE}
        assert dag.tracks_fingerprint("scenes", setting) != tracks_fp
    finally:
        monkeypatch.undo()
        codestamp.code_digest.cache_clear()
    assert after["tracks"] != before["tracks"]
    assert after["map_raster"] == before["map_raster"]  # the rasteriser does not import the noise settings
    assert edited not in codestamp.closure(codestamp.STAGE_CODE["map_raster"].modules)
    assert dag.tracks_fingerprint("scenes", setting) == tracks_fp
