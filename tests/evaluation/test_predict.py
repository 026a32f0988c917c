"""Masked agents as samples and ``lyftprep predict``: a tiny model trained on a synthetic source predicts the chopped
real scene ×3 (whose frame 99 has no future, as the Lyft test set's); the CSV has exactly the masked agents,
l5kit's layout, world-frame offsets, and ``lyftprep score`` takes it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the torch extra is not installed")

from lyftprep.cli import main  # noqa: E402
from lyftprep.evaluation.chop import future_ground_truth  # noqa: E402
from lyftprep.evaluation.csv import read_gt_csv, read_pred_csv  # noqa: E402
from lyftprep.evaluation.metrics import METRICS, score_csv  # noqa: E402
from lyftprep.io import open_store  # noqa: E402
from tests.conftest import GOLDEN  # noqa: E402

CATALOG = """\
version: 1
cache: cache
sources:
  syn:
    synthetic: {{scenes: 2, seed: 0, frames: 40}}
  chopped:
    store: {chopped}/validate.zarr
    map: {sample}/semantic_map.pb
    meta: {sample}/meta.json
    split: validation
    mask: {chopped}/mask.npz
    ground_truth: {chopped}/gt.csv
  whole:
    store: {whole}
    map: {sample}/semantic_map.pb
    meta: {sample}/meta.json
    split: validation
features:
  raster_size_px: [128, 128]
  pixel_size_m: 0.5
  output_grid: 32
  future_steps: 50
noise:
  settings: [none]
"""
REF = GOLDEN / "l5kit_metrics" / "predict"


@pytest.fixture(scope="module")
def trained(real3_chopped, real3_store, real_sample_dir, tmp_path_factory):
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build
    from lyftprep.torch.config import TrainConfig
    from lyftprep.torch.train import train

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("predict")
    path = folder / "catalog.yaml"
    path.write_text(CATALOG.format(chopped=real3_chopped.folder, whole=real3_store, sample=real_sample_dir))
    report = run_build(load_catalog(str(path)), workers=0, progress=False, log=lambda *a: None)
    assert not report.failures, report.failures
    cfg = TrainConfig(
        out=str(folder / "run"), catalog=str(path), source="syn", inputs="trackfree", backbone="tiny", width=8,
        blocks=1, head_channels=16, lstm_hidden=8, batch_size=4, epochs=1, lr=1e-3, checkpoint_every=0,
        log_every=0, threads=1, max_steps=2, seed=0,
    )  # fmt: skip
    train(cfg, log=lambda *a, **k: None)
    return {"catalog": path, "checkpoint": folder / "run" / "last.pt", "chopped": real3_chopped, "folder": folder}


def test_masked_frames_are_the_samples(trained):
    from lyftprep.catalog import Catalog

    cat = Catalog.open(str(trained["catalog"]))
    samples = cat.collect(cat.scan_samples("chopped"), "samples")
    # one sample per chopped scene, at frame N − 1 = 99, which has no future in the chopped store
    assert samples["frame_index"].to_list() == [99, 99, 99]
    assert samples["scene_index"].to_list() == [0, 1, 2]


def test_predict_writes_exactly_the_masked_agents(trained, tmp_path: Path, capsys):
    out = tmp_path / "pred.csv"
    assert main(["predict", "--checkpoint", str(trained["checkpoint"]), "--source", "chopped", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "predicted 30 agents of chopped/none" in printed
    pred = read_pred_csv(out)
    gt = read_gt_csv(trained["chopped"].gt)
    mask = np.load(trained["chopped"].mask)["arr_0"]
    store = open_store(trained["chopped"].store)
    agents = store.read_agents(0, store.n_agents)
    # a row for every masked agent of the chopped store, none for any other, in the mask's row order
    assert np.array_equal(pred.track_id, agents["track_id"][mask].astype(np.int64))
    assert np.array_equal(pred.track_id, gt.track_id) and np.array_equal(pred.timestamp, gt.timestamp)
    assert pred.coords.shape == (30, 3, 50, 2)
    np.testing.assert_array_equal(pred.confs, np.tile([1.0, 0.0, 0.0], (30, 1)))
    assert (pred.coords[:, 1:] == 0).all() and np.abs(pred.coords[:, 0]).max() > 0
    assert out.read_text().splitlines()[0].startswith("timestamp,track_id,conf_0,conf_1,conf_2,coord_x00,coord_y00,")
    # and lyftprep score takes it: every metric finite
    assert main(["score", str(trained["chopped"].gt), str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["agents"] == 30 and set(doc["metrics"]) == set(METRICS)
    assert all(np.isfinite(np.asarray(v)).all() for v in doc["metrics"].values())


def test_world_offsets_are_the_ground_truth_for_a_perfect_model(trained, tmp_path: Path, monkeypatch, real3_store):
    """With the model's output replaced by each agent's own BEV targets, the CSV holds the world-frame futures the
    store gives (the rotation back to the world frame and the join are right)."""
    import lyftprep.torch.predict as predict_mod

    real = predict_mod.sample_predictions

    def perfect(model, ds, batch_size=8, device="cpu", protocol="paper"):
        got = real(model, ds, batch_size, device, protocol)
        targets = []
        for i in range(len(ds)):
            s = ds[i]
            targets.append(s["targets"][..., :2].double().numpy())
        got["pred"] = np.concatenate(targets)
        return got

    monkeypatch.setattr(predict_mod, "sample_predictions", perfect)
    out = tmp_path / "perfect.csv"
    r = predict_mod.predict(str(trained["checkpoint"]), str(out), source="whole", log=lambda *a: None)
    assert r.agents > 100 and not r.masked
    pred = read_pred_csv(out)
    store = open_store(real3_store)
    ts_of = {}
    for s in range(store.n_scenes):
        scene = store.read_scene(s)
        for t, ts in enumerate(scene.timestamp_ns.tolist()):
            ts_of[ts] = (scene, t)
    worst = 0.0
    for k in range(0, len(pred), 37):  # a spread of rows
        scene, t = ts_of[int(pred.timestamp[k])]
        rows = np.arange(scene.agent_offsets[t], scene.agent_offsets[t + 1])
        row = rows[scene.track_id[rows] == pred.track_id[k]][:1]
        xy, avail = future_ground_truth(scene, row, t, 50)
        assert avail.all()  # the paper protocol scores agents with all 50 steps
        worst = max(worst, float(np.abs(pred.coords[k, 0] - xy[0]).max()))
    assert worst < 1e-3  # float32 BEV targets, 5 decimals


def test_predict_counts_agents_outside_the_raster(trained, tmp_path: Path):
    """A mask selecting an agent far from the AV: it is outside every raster, still predicted (zero offsets)."""
    import shutil

    from lyftprep.torch.predict import predict

    chopped = trained["chopped"]
    store = open_store(chopped.store)
    mask = np.load(chopped.mask)["arr_0"].copy()
    _, f1 = store.scene_frame_range(0)
    fr = store.read_frames(f1 - 1, f1)
    a0, a1 = int(fr["agent_index_interval"][0, 0]), int(fr["agent_index_interval"][0, 1])
    ego = fr["ego_translation"][0, :2]
    agents = store.read_agents(a0, a1)
    far = a0 + int(np.argmax(np.linalg.norm(agents["centroid"] - ego, axis=1)))
    assert np.linalg.norm(store.read_agents(far, far + 1)["centroid"][0] - ego) > 40  # beyond a 32 m half-raster
    mask[far] = True
    folder = tmp_path / "set"
    shutil.copytree(chopped.folder, folder)
    np.savez(folder / "mask.npz", mask)
    text = trained["catalog"].read_text().replace(str(chopped.folder), str(folder))
    (tmp_path / "catalog.yaml").write_text(text.replace("cache: cache", f"cache: {trained['folder'] / 'cache2'}"))
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    assert not run_build(load_catalog(str(tmp_path / "catalog.yaml")), workers=0, progress=False,
                         log=lambda *a: None).failures  # fmt: skip
    r = predict(str(trained["checkpoint"]), str(tmp_path / "p.csv"), source="chopped",
                catalog=str(tmp_path / "catalog.yaml"), log=lambda *a: None)  # fmt: skip
    assert r.agents == 31 and r.counts["not_in_sample"] == 1
    assert sum(r.counts.values()) == 31
    pred = read_pred_csv(tmp_path / "p.csv")
    k = int(np.flatnonzero(np.flatnonzero(mask) == far)[0])
    assert (pred.coords[k] == 0).all()


def test_predict_errors(trained, tmp_path: Path, capsys):
    assert main(["predict", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "p.csv")]) != 0
    assert main(["predict", "--checkpoint", str(trained["checkpoint"]), "--source", "nope",
                 "--out", str(tmp_path / "p.csv")]) == 2  # fmt: skip
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "p.csv").exists()


@pytest.mark.skipif(not (REF / "values.json").exists(), reason="no committed l5kit values for a predicted CSV")
def test_committed_prediction_scores_like_l5kit():
    """A CSV written by ``lyftprep predict`` (committed) scored by l5kit's compute_metrics_csv (committed values)."""
    ref = json.loads((REF / "values.json").read_text())
    got = score_csv(GOLDEN / ref["gt"], REF / "pred.csv")
    for name in METRICS:
        np.testing.assert_allclose(np.asarray(got[name]), np.asarray(ref["metrics"][name]), rtol=1e-6, err_msg=name)


def test_evaluate_reports_lyft_metrics_for_a_source_with_ground_truth(trained, tmp_path: Path, capsys):
    import polars as pl

    ckpt = str(trained["checkpoint"])
    assert main(["evaluate", ckpt, "--source", "chopped", "--out", str(tmp_path / "ev.csv")]) == 0
    printed = capsys.readouterr().out
    assert "Lyft metrics (l5kit's protocol" in printed
    lyft = pl.read_csv(tmp_path / "ev.lyft.csv")
    assert lyft["agents"].to_list() == [30] and lyft["noise"].to_list() == ["none"]
    assert "average_displacement_error_oracle" not in pl.read_csv(tmp_path / "ev.csv").columns  # never mixed
    # the in-memory numbers are the CSV's (predict → score) up to its 5 decimals
    assert main(["predict", "--checkpoint", ckpt, "--source", "chopped", "--out", str(tmp_path / "p.csv")]) == 0
    got = score_csv(trained["chopped"].gt, tmp_path / "p.csv")
    for name in ("neg_multi_log_likelihood", "average_displacement_error_oracle", "final_displacement_error_mean"):
        assert lyft[name][0] == pytest.approx(got[name], rel=1e-5)
    # a source without a ground truth gets no Lyft table
    assert main(["evaluate", ckpt, "--source", "whole"]) == 0
    assert "Lyft metrics" not in capsys.readouterr().out


def test_study_report_gains_a_lyft_table(trained, tmp_path: Path):
    from lyftprep.torch.study import load_study, run_study

    study = f"""\
version: 1
name: lyft
catalog: {trained["catalog"]}
models:
  trackfree: {{inputs: trackfree}}
train: {{source: syn}}
evaluate: {{source: whole, lyft_source: chopped, noise: [none], subsets: {{all: null}}}}
training: {{backbone: tiny, width: 8, blocks: 1, head_channels: 16, lstm_hidden: 8, batch_size: 4, max_steps: 1,
           log_every: 0, threads: 1, checkpoint_every: 0}}
build: {{workers: 0}}
out: {tmp_path / "run"}
report: {{dir: {tmp_path / "img"}, prefix: s_, tracking_scores: false}}
"""
    (tmp_path / "study.yaml").write_text(study)
    text = run_study(load_study(tmp_path / "study.yaml"), log=lambda *a: None)
    assert "## Lyft metrics (chopped, l5kit's protocol)" in text
    import polars as pl

    lyft = pl.read_csv(tmp_path / "run" / "lyft_metrics.csv")
    assert lyft["model"].to_list() == ["track-free CNN"] and lyft["agents"].to_list() == [30]
    results = pl.read_csv(tmp_path / "run" / "results.csv")
    assert "neg_multi_log_likelihood" not in results.columns  # the two protocols stay in separate tables
    bad = study.replace("lyft_source: chopped", "lyft_source: whole")
    (tmp_path / "bad.yaml").write_text(bad)
    from lyftprep.errors import BadInputError

    with pytest.raises(BadInputError, match=r"evaluate.lyft_source.*has no ground_truth"):
        run_study(load_study(tmp_path / "bad.yaml"), log=lambda *a: None)
