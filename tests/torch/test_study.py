"""The declared study end to end on a tiny inline catalog (build, train three models, evaluate, report)."""

from __future__ import annotations

import os

import polars as pl
import pytest

from lyftprep.errors import BadInputError
from lyftprep.torch.report import train_eval_table
from lyftprep.torch.study import build_plan, load_study, run_study

STUDY = """\
version: 1
name: tiny
catalog: ../catalog.yaml
models:
  trackfree: {inputs: trackfree}
  trackbased: {inputs: trackbased, compact: true}
  hybrid: {inputs: hybrid}
training: {backbone: resnet50}
small:
  catalog:
    version: 1
    cache: cache
    sources:
      tr: {synthetic: {scenes: 1, seed: 0, frames: 30}}
      va: {synthetic: {scenes: 1, seed: 1, frames: 30}, split: validation}
    features: {raster_size_px: [64, 64], pixel_size_m: 0.5, output_grid: 16, future_steps: 5}
    noise: {settings: [none, idswitch-p0.5-N, tracker-lyft-10hz, drop-p0.5, drop-p0.5+tracker-lyft-10hz]}
  train: {source: tr, also_noise: [idswitch-p0.5-N, drop-p0.5+tracker-lyft-10hz]}
  evaluate: {source: va, noise: all, workers: 0}
  training: {backbone: tiny, width: 8, blocks: 1, head_channels: 16, lstm_hidden: 8, batch_size: 4, max_steps: 3,
             log_every: 0, threads: 1, checkpoint_every: 0}
  build: {workers: 0}
  out: run
  report: {dir: img, prefix: study_tiny_, tracking_scores: true,
           perception_noise: [drop-p0, drop-p0.5, drop-p0.5+tracker-lyft-10hz]}
"""


@pytest.mark.slow
def test_small_study_end_to_end(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY)
    study = load_study(path, small=True)
    assert study.training["backbone"] == "tiny" and study.train_source == "tr"
    text = run_study(study, log=lambda *a: None)
    results = pl.read_csv(tmp_path / "run" / "results.csv")
    assert set(results["model"]) == {"track-free CNN", "track-based CNN", "hybrid CNN-LSTM"}
    evals = ["none", "idswitch-p0.5-N", "tracker-lyft-10hz", "drop-p0.5", "drop-p0.5+tracker-lyft-10hz"]
    assert set(results["noise"]) == set(evals)
    assert set(results["subset"]) == {"all", "fast", "dense", "non-dense"}
    assert set(results["source"]) == {"va"} and set(results["protocol"]) == {"paper"}  # the validation source
    assert (results["agents"] > 0).any() and results["dropped_short_future"].null_count() == 0
    assert "Noise-free comparison" in text and "## Tracking scores of the noise settings (eval source)\n\n|" in text
    assert "Protocol `paper`" in text and "dropped: short future" in text
    assert (tmp_path / "run" / "results.json").exists()
    # training under noise: the track-based models also trained on the switch setting, each scored on both
    runs = results.select("model", "train_noise").unique().sort("model", "train_noise").rows()
    det = "drop-p0.5+tracker-lyft-10hz"  # a detection setting (built samples), the tracker on top
    assert runs == [
        ("hybrid CNN-LSTM", det), ("hybrid CNN-LSTM", "idswitch-p0.5-N"), ("hybrid CNN-LSTM", "none"),
        ("track-based CNN", det), ("track-based CNN", "idswitch-p0.5-N"), ("track-based CNN", "none"),
        ("track-free CNN", "none"),
    ]  # fmt: skip
    assert (tmp_path / "run" / "trackbased.train-idswitch-p0.5-N" / "last.pt").exists()
    assert (tmp_path / "run" / f"hybrid.train-{det}" / "last.pt").exists()
    for metric in ("ADE", "FDE", "AT", "CT"):
        matrix = train_eval_table(results, metric)
        assert matrix.columns == ["model", "trained on", *evals] and matrix.height == 6
        assert matrix.filter(pl.col("trained on") == det).height == 2  # the detection row of each model
        for row in matrix.iter_rows(named=True):  # each cell is its own (model, train, eval) row of the results
            for ev in evals:
                want = results.filter(
                    (pl.col("model") == row["model"]) & (pl.col("train_noise") == row["trained on"])
                    & (pl.col("noise") == ev) & (pl.col("subset") == "all")
                )[metric]  # fmt: skip
                assert want.len() == 1 and row[ev] == pytest.approx(want[0], nan_ok=True)
        assert f"Training under noise: {metric}" in text
    assert os.path.exists(tmp_path / "img" / "study_tiny_train_eval.png")
    # prediction under detection noise: the models scored on the built settings, the same agents as under none,
    # the missed ones counted; a sweep per family from its 0 point (none; the tracker alone for the one on top)
    base = results.filter((pl.col("train_noise") == "none") & (pl.col("subset") == "all"))
    by = {(r["model"], r["noise"]): r for r in base.iter_rows(named=True)}
    for m in ("track-free CNN", "track-based CNN", "hybrid CNN-LSTM"):
        assert by[(m, "drop-p0.5")]["agents"] == by[(m, "none")]["agents"] == by[(m, det)]["agents"] > 0
        assert by[(m, "none")]["gt_detection_missing"] == 0 == by[(m, "tracker-lyft-10hz")]["gt_detection_missing"]
        assert 0 < by[(m, "drop-p0.5")]["gt_detection_missing"] < by[(m, "drop-p0.5")]["agents"]
        assert by[(m, "drop-p0.5")]["gt_detection_duplicated"] == 0
    sweep = text.split("## Prediction under perception noise")[1].split("\n## ")[0]
    lines = [[c.strip() for c in line.strip("|").split("|")] for line in sweep.splitlines() if line.startswith("| ")]
    head, body = lines[0], lines[1:]
    assert head[:4] == ["sweep", "level", "setting", "model"] and "gt detection missing" in head
    col = {h: i for i, h in enumerate(head)}
    assert {(r[col["sweep"]], r[col["setting"]]) for r in body} == {
        ("drop", "none"), ("drop", "drop-p0.5"),
        ("drop + tracker-lyft-10hz", "tracker-lyft-10hz"), ("drop + tracker-lyft-10hz", det),
    } and len(body) == 4 * 3  # fmt: skip
    for r in body:  # each row's counts are its results row's
        want = by[(r[col["model"]], r[col["setting"]])]
        assert int(r[col["gt detection missing"]]) == want["gt_detection_missing"]
        assert int(r[col["scored"]]) == want["agents"] and float(r[col["ADE"]]) == pytest.approx(want["ADE"], 1e-3)
    assert os.path.exists(tmp_path / "img" / "study_tiny_perception_noise.png")
    # tracking under detection noise: scored as tracking on the eval source, its agents counted
    perception = text.split("## Tracking under perception noise")[1]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in perception.splitlines() if "drop-p" in line}
    assert list(rows) == ["drop-p0", "drop-p0.5", "drop-p0.5+tracker-lyft-10hz"]
    head = [h.strip("| ") for h in perception.splitlines()[4].split(" | ")]
    missing = head.index("gt_detection_missing")
    assert rows["drop-p0"][missing].strip() == "0" and int(rows["drop-p0.5"][missing]) > 0
    page = (tmp_path / "run" / "report.html").read_text()  # the same report as one page, figures embedded
    assert page.count("<table>") == text.count("\n|---") and page.count("data:image/png;base64,") >= 2
    assert "Training under noise: ADE" in page and "Tracking scores" in page and "perception noise" in page
    assert "Prediction under perception noise" in page and page.count("data:image/png;base64,") >= 3
    assert os.path.exists(tmp_path / "img" / "study_tiny_subsets.png")
    # a rerun reuses everything
    again = run_study(load_study(path, small=True), log=lambda *a: None)
    assert again.split("## Tracking")[0] == text.split("## Tracking")[0]


def test_study_refuses_to_score_its_training_source_before_building(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY.replace("evaluate: {source: va,", "evaluate: {source: tr,"))
    with pytest.raises(BadInputError, match=r"'tr'.*--allow-train-source.*allow_train_source"):
        run_study(load_study(path, small=True), log=lambda *a: None)
    assert not (tmp_path / "run" / "cache").exists()  # refused before anything was built
    for old, new, key in (
        ("also_noise: [idswitch-p0.5-N,", "also_noise: [drop-p0.1,", r"unknown noise setting 'drop-p0\.1'"),
        ("perception_noise: [drop-p0,", "perception_noise: [idswitch-p0.1-1,", r"perception_noise.*not a detection"),
        ("perception_noise: [drop-p0,", "perception_noise: [drop-p2,", r"perception_noise.*drop-p2.*\[0, 1\]"),
    ):
        path.write_text(STUDY.replace(old, new))
        with pytest.raises(BadInputError, match=key):
            run_study(load_study(path, small=True), log=lambda *a: None)
        assert not (tmp_path / "run" / "cache").exists()  # refused before anything was built
    path.write_text(STUDY.replace("evaluate: {source: va,", "evaluate: {protocol: best,"))
    with pytest.raises(BadInputError, match=r"evaluate\.protocol"):
        load_study(path, small=True)


def test_study_errors_name_the_key(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text("version: 1\ncatalog: c.yaml\nmodels: {a: {inputs: trackfree, lr: fast}}\n")
    with pytest.raises(BadInputError, match=r"models\.a"):
        load_study(path)
    path.write_text("version: 1\ncatalog: c.yaml\nmodels: {a: {inputs: trackfree}}\n")
    with pytest.raises(BadInputError, match="small"):
        load_study(path, small=True)
    path.write_text("version: 1\ncatalgo: c.yaml\n")
    with pytest.raises(BadInputError, match="catalgo"):
        load_study(path)


def test_repo_study_file_parses():
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    full = load_study(os.path.join(repo, "pipelines", "study.yaml"))
    small = load_study(os.path.join(repo, "pipelines", "study.yaml"), small=True)
    assert full.training["backbone"] == "resnet50" and full.training["batch_size"] == 4
    assert full.also_train_noise == ("tracker-lyft-10hz",)
    assert small.also_train_noise == ("idswitch-p0.2-1", "drop-p0.2+tracker-lyft-10hz")  # a switch, a detection row
    declared = small.catalog["noise"]["settings"]  # `evaluate.noise: all` scores the prediction models on each
    assert small.eval_noise == "all" and set(small.perception_noise) <= set(declared)
    assert {"drop-p0", "drop-p0.5", "jitter-1m", "jitter-1m+tracker-lyft-10hz", "tracker-lyft-10hz"} <= set(declared)
    assert full.training["lr"] == 1e-4 and full.training["lr_decay_every"] == 200000
    assert small.training["backbone"] == "tiny" and isinstance(small.catalog, dict)
    assert set(full.models) == set(small.models) == {"trackfree", "trackbased", "hybrid"}
    # the full study trains on the train split and scores the validation split (`lyftprep init`'s source names)
    assert (full.train_source, full.eval_source, full.protocol) == ("train", "validate", "paper")
    assert not full.allow_train_source and full.catalog.endswith("lyft.yaml")
    assert {k: full.training[k] for k in ("alpha_at", "beta_at", "alpha_ct", "beta_ct")} == {
        "alpha_at": 0.3, "beta_at": 0.05, "alpha_ct": 0.1, "beta_ct": 0.05
    }  # fmt: skip
    # the small one: a synthetic pair, two seeds, splits train and validation, the paper's protocol
    sources = small.catalog["sources"]
    train, val = sources[small.train_source], sources[small.eval_source]
    assert (train["split"], val["split"], small.protocol) == ("train", "validation", "paper")
    assert train["synthetic"]["seed"] != val["synthetic"]["seed"]


def test_the_train_source_builds_only_what_is_trained_on(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY)
    study = load_study(path, small=True)
    every = ["none", "idswitch-p0.5-N", "tracker-lyft-10hz", "drop-p0.5", "drop-p0.5+tracker-lyft-10hz"]
    assert build_plan(study, "tr", "va", None, every) == [
        (["tr"], ["none", "idswitch-p0.5-N", "drop-p0.5+tracker-lyft-10hz"]), (["va"], every),
    ]  # fmt: skip
    assert build_plan(study, "tr", "va", "va_chopped", ["none"]) == [
        (["tr"], ["none", "idswitch-p0.5-N", "drop-p0.5+tracker-lyft-10hz"]), (["va", "va_chopped"], ["none"]),
    ]  # fmt: skip
    assert build_plan(study, "tr", "tr", None, ["drop-p0.5"]) == [
        (["tr"], ["none", "idswitch-p0.5-N", "drop-p0.5+tracker-lyft-10hz", "drop-p0.5"]),
    ]  # scoring the training source (allow_train_source): one build
