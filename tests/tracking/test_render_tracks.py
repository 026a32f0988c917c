"""Seeing a noise setting: the marks (switch, false, missed) are where the setting errs, and the CLI plays it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.cli import main as cli_main
from lyftprep.render_tracks import identity_rgb, render_tracking_frame, tracking_marks
from lyftprep.tracking.composition import Composition, run_composition
from lyftprep.tracking.perception import Detections
from lyftprep.tracking.settings import Identities
from tests.tracking.conftest import scene_from_rows


def two_cars():
    """Cars 1 and 2 side by side for 6 frames, 4 m apart, 20 m ahead of the AV."""
    rows = [(f, t, 2.0 * f, 4.0 * (t - 1)) for f in range(6) for t in (1, 2)]
    frame, tid, x, y = map(np.array, zip(*rows))
    scene = scene_from_rows(frame, tid, np.stack([x, y], 1))
    ego = np.zeros_like(scene.ego_translation_m)
    ego[:, 0] = 2.0 * np.arange(scene.n_frames) - 20.0
    rot = np.broadcast_to(np.eye(3), scene.ego_rotation.shape).copy()
    return dataclasses.replace(scene, ego_translation_m=ego, ego_rotation=rot, _cache={})


def test_marks_find_switches_false_and_missed_detections():
    scene = two_cars()
    # identities swap from frame 3 on (a permanent swap: one switch mark per car, at frame 3)
    ids = np.where(scene.agent_frame >= 3, 3 - scene.track_id, scene.track_id)
    marks = tracking_marks(scene, Detections.of(scene), Identities(ids, np.ones(scene.n_agents, bool), {}))
    assert set(scene.agent_frame[marks.switch].tolist()) == {3} and marks.switch.sum() == 2
    assert not marks.false.any() and not marks.missed.any()
    # a false positive and a miss
    det, ident = run_composition(scene, Composition.parse("fp-r1+drop-p0.3", seed=1))
    marks = tracking_marks(scene, det, ident)
    np.testing.assert_array_equal(marks.false, det.source_row < 0)
    kept = np.zeros(scene.n_agents, bool)
    kept[det.source_row[det.source_row >= 0]] = True
    np.testing.assert_array_equal(marks.missed, ~kept)
    assert marks.false.any() and marks.missed.any()


def test_latency_rows_count_as_seen_objects():
    scene = two_cars()
    det, ident = run_composition(scene, Composition.parse("latency-1f"))
    marks = tracking_marks(scene, det, ident)
    np.testing.assert_array_equal(marks.missed, scene.agent_frame == 0)  # only the empty first frame misses


def test_frames_draw_both_panels_and_the_marks():
    scene = two_cars()
    det, ident = run_composition(scene, Composition.parse("fp-r3", seed=2))
    marks = tracking_marks(scene, det, ident)
    img = render_tracking_frame(scene, det, ident, marks, 2, "fp-r3")
    assert img.shape == (384, 2 * 384 + 2, 3) and img.dtype == np.uint8
    left, right = img[:, :384], img[:, 386:]
    body = slice(24, 360)  # below the title, above the legend
    for panel in (left, right):
        colourful = panel[body].max(-1).astype(int) - panel[body].min(-1) > 60  # identity colours, not grey text
        assert colourful.sum() > 50
    f = int(det.scene.agent_frame[det.source_row < 0][0])
    img = render_tracking_frame(scene, det, ident, marks, f, "fp-r3")
    assert (np.abs(img[:, 386:].astype(int) - (230, 20, 20)).sum(-1) < 40).any()  # the false positive's red cross
    with pytest.raises(IndexError):
        render_tracking_frame(scene, det, ident, marks, 99, "x")
    a, b, c = identity_rgb(np.array([1, 2, 1]))
    assert (a != b).any() and a.tolist() == c.tolist()


def test_render_cli_animates_a_setting(real_zarr, tmp_path, capsys):
    pil = pytest.importorskip("PIL.Image")
    gif = tmp_path / "play.gif"
    name = "drop-p0.1+jitter-0.3m+tracker-nuscenes-verbatim"
    argv = ["render", "--store", str(real_zarr), "--noise", name, "--animate", str(gif), "--frames", "10:22"]
    assert cli_main([*argv, "--step", "3"]) == 0
    with pil.open(gif) as im:
        assert im.n_frames == 4 and im.size == (770, 384)
    png = tmp_path / "one.png"
    assert cli_main(["render", "--store", str(real_zarr), "--noise", "idswitch-p0.2-N", "--out", str(png)]) == 0
    assert png.stat().st_size > 0
    capsys.readouterr()
    assert cli_main([*argv[:-2], "--frames", "5:400"]) == 2
    assert "248 frames" in capsys.readouterr().err
    assert cli_main(["render", "--store", str(real_zarr), "--animate", str(gif)]) == 2
    assert "needs --noise" in capsys.readouterr().err
    assert cli_main(["render", "--store", str(real_zarr), "--noise", "drop-p2", "--animate", str(gif)]) == 2
    assert "drop-p2" in capsys.readouterr().err


RENDER_CATALOG = """\
version: 1
cache: cache
sources:
  syn: {synthetic: {scenes: 1, seed: 2, frames: 30}}
features: {raster_size_px: [64, 64], pixel_size_m: 0.5, output_grid: 16, future_steps: 5}
noise:
  seed: 4
  settings: [none, idswitch-p0.5-1, drop-p0.3+tracker-lyft-10hz]
"""


@pytest.fixture(scope="module")
def built_catalog(tmp_path_factory):
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    path = tmp_path_factory.mktemp("render-built") / "catalog.yaml"
    path.write_text(RENDER_CATALOG)
    report = run_build(load_catalog(str(path)), workers=0, progress=False, log=lambda *a: None)
    assert not report.failures
    return path


def test_render_reads_a_built_setting_from_the_catalogs_cache(built_catalog, tmp_path, capsys, monkeypatch):
    import polars as pl

    from lyftprep.catalog import Catalog
    from lyftprep.cli.render import _built
    from lyftprep.io import open_store
    from lyftprep.pipeline.inputs import resolve_inputs
    from lyftprep.tracking.composition import run_setting
    from lyftprep.tracking.settings import assign_identities

    cat = Catalog.open(str(built_catalog))
    scene = open_store(resolve_inputs(cat.fs, cat.config.source("syn")).store).read_scene(0)
    det_name = "drop-p0.3+tracker-lyft-10hz"
    det, ident = _built(cat, "syn", 0, scene, det_name)  # the built rows, checked against the recomputation
    want_det, _ = run_setting(scene, cat.config.setting(det_name))  # the catalog's seed (4)
    np.testing.assert_array_equal(det.source_row, want_det.source_row)
    seed0, _ = run_composition(scene, Composition.parse(det_name, seed=0))
    assert not np.array_equal(seed0.source_row, det.source_row)  # what `--store` would draw is another picture
    np.testing.assert_array_equal(ident.track_id, cat.tracks("syn", det_name)["track_id"].to_numpy())
    assert (det.source_row < 0).sum() == 0 and det.scene.n_agents < scene.n_agents  # rows were dropped
    _, sw = _built(cat, "syn", 0, scene, "idswitch-p0.5-1")
    np.testing.assert_array_equal(sw.track_id, assign_identities(scene, cat.config.setting("idswitch-p0.5-1")).track_id)
    assert _built(cat, "syn", 0, scene, "jitter-0.5m") is None  # not declared: not in the cache
    assert _built(cat, "syn", 0, scene, "tracker-lyft-10hz") is None

    png = tmp_path / "f.png"
    base = ["render", "--catalog", str(built_catalog), "--frame", "5", "--out", str(png)]
    assert cli_main([*base, "--noise", det_name]) == 0
    assert "read from the built cache" in capsys.readouterr().err and png.stat().st_size > 0
    assert cli_main([*base, "--noise", "jitter-0.5m"]) == 0
    assert "computed here (seed 4" in capsys.readouterr().err  # the catalog's noise seed all the same
    assert cli_main([*base, "--noise", det_name, "--seed", "9"]) == 0  # another seed than the built one
    assert "computed here (seed 9" in capsys.readouterr().err

    # a built table that is not what the setting gives (another lyftprep built it): refused, naming the cache
    real = Catalog.tracks

    def tampered(self, source=None, noise="none"):
        df = real(self, source, noise)
        return df.with_columns(
            pl.when(pl.int_range(pl.len()) == 3).then(-7).otherwise(pl.col("track_id")).alias("track_id")
        )

    monkeypatch.setattr(Catalog, "tracks", tampered)
    assert cli_main([*base, "--noise", det_name]) == 2
    err = capsys.readouterr().err
    assert "differs from the setting recomputed here (column 'track_id')" in err and "lyftprep build" in err
