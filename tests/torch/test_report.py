"""The report states its protocol and, per row, the agents it counts; it never mixes protocols."""

from __future__ import annotations

import json

import polars as pl
import pytest

from lyftprep.errors import BadInputError
from lyftprep.torch.report import load_results, noise_free_table, results_json, subsets_table, write_report


def _results(protocol: str = "paper") -> pl.DataFrame:
    rows = []
    for model, ade in (("track-free CNN", 2.0), ("hybrid CNN-LSTM", 1.5)):
        for subset, n in (("all", 40), ("fast", 20), ("dense", 5), ("non-dense", 8)):
            rows.append(
                {"model": model, "source": "val", "split": "validation", "protocol": protocol, "horizon_steps": 30,
                 "horizon_s": 3.0, "noise": "none", "subset": subset, "agents": n, "dropped_shared_cell": n // 10,
                 "dropped_short_future": n // 4, "AT": 1.0, "CT": 0.5, "ADE": ade, "FDE": 2 * ade}
            )  # fmt: skip
    return pl.DataFrame(rows)


def test_tables_count_the_agents_of_every_row():
    df = _results()
    table = noise_free_table(df)
    assert table["scored"].to_list() == ["40", "40"]
    assert table["dropped: shared cell"].to_list() == ["4", "4"] and table["dropped: short future"][0] == "10"
    subsets = subsets_table(df).filter(pl.col("model") == "hybrid CNN-LSTM")
    assert subsets["subset"].to_list() == ["all", "fast", "dense", "non-dense"]
    assert subsets["scored"].to_list() == ["40", "20", "5", "8"]
    assert subsets["dropped: short future"].to_list() == ["10", "5", "1", "2"]


def test_report_states_the_protocol(tmp_path):
    text, pngs = write_report(_results(), str(tmp_path), prefix="t_")
    assert "Protocol `paper`: agents with all H = 30 future steps (3 s)" in text and "FDE at step H" in text
    assert "Scored on: val / validation" in text
    assert pngs == [str(tmp_path / "t_subsets.png")]
    doc = json.loads(json.dumps(results_json(_results())))
    assert doc["protocol"] == "paper" and doc["horizon_steps"] == 30
    assert all("dropped_shared_cell" in r for r in doc["rows"])


def test_one_report_one_protocol(tmp_path):
    mixed = pl.concat([_results("paper"), _results("available")])
    with pytest.raises(BadInputError, match="several protocols"):
        write_report(mixed, str(tmp_path))


def test_results_from_before_protocols_read_as_available(tmp_path):
    old = _results().drop("protocol", "horizon_steps", "horizon_s", "dropped_shared_cell", "dropped_short_future")
    path = tmp_path / "old.csv"
    old.write_csv(path)
    df = load_results([str(path)])
    assert set(df["protocol"]) == {"available"} and df["dropped_shared_cell"].null_count() == df.height
    text, _ = write_report(df, str(tmp_path))
    assert "Protocol `available` (horizon not recorded" in text
    assert noise_free_table(df)["dropped: shared cell"].to_list() == ["–", "–"]


def test_tracking_scores_carry_hota_and_motp(small_catalog):
    """``lyftprep report --tracking-scores`` and the study print these columns (issue 26): MOTA, MOTP, IDF1,
    IDSW, fragmentations and HOTA with DetA / AssA, from the cached tracks tables."""
    from lyftprep.torch.report import TRACKING_COLUMNS, tracking_scores
    from lyftprep.tracking.scoring import score_settings
    from tests.torch.conftest import NOISY

    scores = tracking_scores(small_catalog, "syn", [NOISY])
    assert {"hota", "deta", "assa", "motp_m", "mota", "idf1", "num_switches", "num_fragmentations"} <= set(
        TRACKING_COLUMNS
    )
    row = scores.select(list(TRACKING_COLUMNS)).row(0, named=True)
    assert row["noise"] == NOISY and row["num_switches"] > 0
    assert 0.0 < row["assa"] < 1.0 and row["deta"] == 1.0  # switches hurt association only
    assert row["hota"] == pytest.approx((row["deta"] * row["assa"]) ** 0.5, rel=0.05)
    # the cached tables give what recomputing the setting gives
    from lyftprep.io import open_store
    from lyftprep.pipeline.inputs import resolve_inputs

    inputs = resolve_inputs(small_catalog.cache, small_catalog.config.source("syn"), generate=False)
    store = open_store(inputs.store)
    scenes = [store.read_scene(i) for i in range(store.n_scenes)]
    fresh = score_settings(scenes, [small_catalog.config.setting(NOISY)], per_scene=False).row(0, named=True)
    for k in ("hota", "deta", "assa", "mota", "idf1", "motp_m"):
        assert row[k] == pytest.approx(fresh[k], rel=1e-12), k


def _matrix_results() -> pl.DataFrame:
    """Every (model, train, eval) pair with its own ADE: 100 * model + 10 * train + eval (metres)."""
    rows = []
    models = {"track-free CNN": ["none"], "track-based CNN": ["none", "idswitch-p0.1-1", "tracker-lyft-10hz"]}
    evals = ["none", "idswitch-p0.1-1", "tracker-lyft-10hz", "idswitch-p0.5-1"]
    for i, (model, trains) in enumerate(models.items()):
        for j, tr in enumerate(trains):
            for k, ev in enumerate(evals):
                for subset in ("all", "fast"):
                    v = 100.0 * i + 10.0 * j + k + (0.5 if subset == "fast" else 0.0)
                    rows.append(
                        {"model": model, "train_noise": tr, "source": "val", "protocol": "paper", "noise": ev,
                         "subset": subset, "agents": 40, "dropped_shared_cell": 1, "dropped_short_future": 2,
                         "AT": v + 0.1, "CT": v + 0.2, "ADE": v, "FDE": v + 0.3}
                    )  # fmt: skip
    return pl.DataFrame(rows)


def test_train_eval_matrix_cells_come_from_their_pairs(tmp_path):
    from lyftprep.torch.report import matrix_cells, train_eval_sections, train_eval_table

    df = _matrix_results()
    table = train_eval_table(df, "ADE")
    # only the model trained on several settings; none first; one column per eval setting, in evaluation order
    assert table.columns == ["model", "trained on", "none", "idswitch-p0.1-1", "tracker-lyft-10hz", "idswitch-p0.5-1"]
    assert table["trained on"].to_list() == ["none", "idswitch-p0.1-1", "tracker-lyft-10hz"]
    assert table.select(table.columns[2:]).rows() == [
        (100.0, 101.0, 102.0, 103.0), (110.0, 111.0, 112.0, 113.0), (120.0, 121.0, 122.0, 123.0)
    ]  # fmt: skip
    assert train_eval_table(df, "FDE", "fast")["none"].to_list() == [100.8, 110.8, 120.8]
    assert matrix_cells(df, "CT")[("track-free CNN", "none", "idswitch-p0.5-1")] == pytest.approx(3.2)
    sections = train_eval_sections(df, str(tmp_path), prefix="m_")
    assert [s.heading.split(":")[1].split("(")[0].strip() for s in sections] == ["ADE", "FDE", "AT", "CT"]
    assert sections[0].figures == [str(tmp_path / "m_train_eval.png")] and (tmp_path / "m_train_eval.png").exists()
    with pytest.raises(ValueError, match="two rows for model 'track-based CNN' trained on 'none'"):
        matrix_cells(pl.concat([df, df.head(1).with_columns(pl.lit("track-based CNN").alias("model"))]))
    # trained on one setting only: no matrix
    assert train_eval_table(df.filter(pl.col("train_noise") == "none")) is None
    assert train_eval_sections(df.drop("train_noise"), str(tmp_path)) == []


def test_cli_report_of_a_study_s_results_shows_the_matrix(tmp_path, capsys):
    from lyftprep.cli import main

    csv = tmp_path / "results.csv"
    _matrix_results().write_csv(csv)
    md, page = tmp_path / "r.md", tmp_path / "r.html"
    args = ["report", str(csv), "--out-dir", str(tmp_path), "--markdown", str(md), "--html", str(page)]
    assert main(args) == 0
    text = md.read_text()
    # the paper's tables from the models trained on `none`: one row per model (ADE 0 and 100), not one per run
    noise_free = text.split("## Noise-free comparison")[1].split("## ")[0]
    assert [line.split(" | ")[3] for line in noise_free.splitlines() if "CNN" in line] == ["0.000", "100.000"]
    assert "## Training under noise: ADE" in text and "| track-based CNN | tracker-lyft-10hz | 120.000 |" in text
    assert page.read_text().count("<table>") == text.count("\n|---")


def _detection_results() -> pl.DataFrame:
    """Results under two detection sweeps (drop; jitter with the tracker on top) and their 0 points; ADE grows
    with the level, the missed agents with the drop chance."""
    base = _results().filter(pl.col("subset").is_in(["all", "dense"]))
    frames = []
    levels = {"none": (0.0, 0), "drop-p0.2": (0.2, 8), "drop-p0.5": (0.5, 20), "tracker-lyft-10hz": (0.1, 0),
              "jitter-0.3m+tracker-lyft-10hz": (0.3, 0), "jitter-1m+tracker-lyft-10hz": (1.0, 0)}  # fmt: skip
    for name, (bump, missing) in levels.items():
        counts = [pl.lit(missing).alias("gt_detection_missing"), pl.lit(0).alias("gt_detection_duplicated")]
        frames.append(
            base.with_columns(pl.lit(name).alias("noise"), pl.col("ADE") + bump, pl.col("FDE") + 2 * bump, *counts)
        )
    return pl.concat(frames)


def test_detection_sweeps_group_the_settings_by_family_with_their_zero_points():
    from lyftprep.torch.report import detection_sweeps

    sweeps = detection_sweeps(_detection_results())
    assert [(s.label, s.level_label) for s in sweeps] == [
        ("drop", "missed-detection chance p"), ("jitter + tracker-lyft-10hz", "position jitter σ (m)"),
    ]  # fmt: skip
    assert sweeps[0].points == ((0.0, "none"), (0.2, "drop-p0.2"), (0.5, "drop-p0.5"))
    assert sweeps[1].points == (
        (0.0, "tracker-lyft-10hz"), (0.3, "jitter-0.3m+tracker-lyft-10hz"), (1.0, "jitter-1m+tracker-lyft-10hz"),
    )  # the tracker alone on the dataset's boxes is the 0 point of the sweep on the tracker  # fmt: skip
    one_level = _detection_results().filter(pl.col("noise").is_in(["none", "drop-p0.2", "tracker-lyft-10hz"]))
    assert [s.label for s in detection_sweeps(one_level)] == ["drop"]  # a lone level beside no 0 point: no sweep


def test_perception_section_scores_every_level_and_counts_the_missed_agents(tmp_path):
    from lyftprep.torch.report import PERCEPTION_HEADING, perception_table, report_sections

    df = _detection_results()
    table = perception_table(df)
    assert table.height == 6 * 2  # six levels in all, two models
    row = table.filter((pl.col("setting") == "drop-p0.5") & (pl.col("model") == "hybrid CNN-LSTM")).row(0, named=True)
    assert row["ADE"] == pytest.approx(2.0) and row["FDE"] == pytest.approx(4.0) and row["scored"] == 40
    assert row["ADE dense"] == pytest.approx(2.0) and row["level"] == "p = 0.5"
    assert row["gt detection missing"] == "20" and row["gt detection duplicated"] == "0"
    zero = table.filter(pl.col("setting") == "none")
    assert zero["sweep"].to_list() == ["drop", "drop"] and zero["gt detection missing"].to_list() == ["0", "0"]
    sections = {s.heading: s for s in report_sections(df, str(tmp_path), prefix="t_")}
    sec = sections[PERCEPTION_HEADING]
    assert sec.figures == [str(tmp_path / "t_perception_noise.png")] and "PROTOCOL.md" in sec.text
    assert (tmp_path / "t_perception_noise.png").stat().st_size > 10_000
    assert perception_table(_results()) is None  # no detection setting evaluated: no section
