"""lyftprep's Lyft metrics equal l5kit 1.5.0's compute_metrics_csv (tests/golden/l5kit_metrics), the CSVs round-trip
byte for byte, and bad files fail with errors naming the file and agent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lyftprep.cli import main
from lyftprep.errors import BadInputError
from lyftprep.evaluation.csv import read_gt_csv, read_pred_csv, write_gt_csv, write_pred_csv
from lyftprep.evaluation.metrics import METRICS, agent_metrics, lyft_metrics, score_csv
from tests.conftest import GOLDEN

REF = GOLDEN / "l5kit_metrics"
VALUES = json.loads((REF / "values.json").read_text())["cases"]


def _assert_metrics_equal(ours: dict, theirs: dict) -> None:
    assert set(ours) == set(theirs) == set(METRICS)
    for name in METRICS:
        np.testing.assert_allclose(np.asarray(ours[name]), np.asarray(theirs[name]), rtol=1e-6, atol=0, err_msg=name)


@pytest.mark.parametrize("case", sorted(VALUES))
def test_score_csv_equals_l5kit(case: str):
    ref = VALUES[case]
    got = score_csv(GOLDEN / ref["gt"], REF / f"{case}.csv")
    _assert_metrics_equal(got, ref["metrics"])
    assert np.asarray(got["time_displace"]).shape == (50,) and np.asarray(got["prob_true_mode"]).shape == (3,)


@pytest.mark.parametrize("case", sorted(VALUES))
def test_pred_csv_round_trips_byte_for_byte(case: str, tmp_path: Path):
    """Reading l5kit's write_pred_csv output and writing it again gives the same bytes (layout, 5 decimals, confs)."""
    p = read_pred_csv(REF / f"{case}.csv")
    used = p.confs.any(axis=0)  # the modes l5kit was given (the others are its zero padding)
    modes = int(np.flatnonzero(used)[-1]) + 1
    if modes == 1:
        write_pred_csv(tmp_path / "p.csv", p.timestamp, p.track_id, p.coords[:, 0])
    else:
        write_pred_csv(tmp_path / "p.csv", p.timestamp, p.track_id, p.coords[:, :modes], p.confs[:, :modes])
    assert (tmp_path / "p.csv").read_bytes() == (REF / f"{case}.csv").read_bytes()


def test_gt_csv_round_trips_byte_for_byte(tmp_path: Path):
    src = GOLDEN / "l5kit_chop/real3/validate_chopped_100/gt.csv"
    write_gt_csv(tmp_path / "gt.csv", read_gt_csv(src))
    assert (tmp_path / "gt.csv").read_bytes() == src.read_bytes()


def test_in_memory_equals_csv():
    """lyft_metrics on arrays (single-mode padded to 3 modes, as the CSV is) gives the file's numbers."""
    ref = VALUES["real3_single"]
    gt, p = read_gt_csv(GOLDEN / ref["gt"]), read_pred_csv(REF / "real3_single.csv")
    order = np.lexsort((p.timestamp, p.track_id))
    gorder = np.lexsort((gt.timestamp, gt.track_id))
    got = lyft_metrics(gt.coords[gorder], p.coords[order, 0], None, gt.avails[gorder])
    _assert_metrics_equal(got, ref["metrics"])


def test_availability_rules_by_hand():
    """Averages divide by T whatever is available; FDE takes step T − 1 even when unavailable (then 0)."""
    gt = np.zeros((1, 4, 2))
    pred = np.zeros((1, 1, 4, 2))
    pred[0, 0, :, 0] = [1.0, 2.0, 3.0, 4.0]
    avails = np.array([[1.0, 1.0, 0.0, 0.0]])
    m = agent_metrics(gt, pred, np.ones((1, 1)), avails)
    assert m["average_displacement_error_oracle"][0] == pytest.approx((1 + 2) / 4)
    assert m["final_displacement_error_oracle"][0] == 0.0
    assert m["neg_multi_log_likelihood"][0] == pytest.approx(0.5 * (1 + 4))
    assert m["rmse"][0] == pytest.approx(np.sqrt(2 * 2.5 / 4))
    np.testing.assert_allclose(m["time_displace"][0], [1, 2, 0, 0])
    # far-off modes: the log-sum-exp guard keeps the nll finite
    far = np.full((1, 2, 4, 2), 1e3)
    m = agent_metrics(gt, far, np.array([[0.5, 0.5]]), np.ones((1, 4)))
    assert np.isfinite(m["neg_multi_log_likelihood"]).all()
    assert m["neg_multi_log_likelihood"][0] == pytest.approx(0.5 * 4 * 2e6 - np.log(1.0))


def test_missing_unknown_and_repeated_agents(tmp_path: Path):
    gt_path = GOLDEN / "l5kit_chop/real3/validate_chopped_100/gt.csv"
    p = read_pred_csv(REF / "real3_single.csv")
    write_pred_csv(tmp_path / "missing.csv", p.timestamp[1:], p.track_id[1:], p.coords[1:, 0])
    with pytest.raises(BadInputError, match=r"missing.csv'.*1 agent\(s\) of the ground truth have no prediction"):
        score_csv(gt_path, tmp_path / "missing.csv")
    tid = p.track_id.copy()
    tid[0] = 999_999
    write_pred_csv(tmp_path / "unknown.csv", p.timestamp, tid, p.coords[:, 0])
    with pytest.raises(BadInputError, match=r"not in the ground truth \(first: track_id 999999"):
        score_csv(gt_path, tmp_path / "unknown.csv")
    rep = np.r_[np.arange(len(p)), 0]
    write_pred_csv(tmp_path / "rep.csv", p.timestamp[rep], p.track_id[rep], p.coords[rep, 0])
    with pytest.raises(BadInputError, match=r"appears 2 times"):
        score_csv(gt_path, tmp_path / "rep.csv")


def test_bad_files_name_the_file(tmp_path: Path):
    gt_path = GOLDEN / "l5kit_chop/real3/validate_chopped_100/gt.csv"
    text = (REF / "real3_two_modes.csv").read_text()
    (tmp_path / "header.csv").write_text(text.replace("conf_1", "confidence_1", 1))
    with pytest.raises(BadInputError, match=r"header.csv'.*column 3 is 'confidence_1', expected 'conf_1'"):
        score_csv(gt_path, tmp_path / "header.csv")
    lines = text.splitlines()
    first = lines[1].split(",")
    first[2] = "0.9"  # confidences no longer sum to 1
    (tmp_path / "conf.csv").write_text("\n".join([lines[0], ",".join(first), *lines[2:]]) + "\n")
    with pytest.raises(BadInputError, match=r"conf.csv'.*row 1 \(track_id \d+, timestamp \d+\): confidences sum"):
        score_csv(gt_path, tmp_path / "conf.csv")
    with pytest.raises(BadInputError, match=r"ground-truth file .*nope.csv'.*cannot be read"):
        score_csv(tmp_path / "nope.csv", REF / "real3_two_modes.csv")
    # a ground truth with another number of steps
    gt = read_gt_csv(gt_path)
    gt.coords, gt.avails = gt.coords[:, :30], gt.avails[:, :30]
    write_gt_csv(tmp_path / "gt30.csv", gt)
    with pytest.raises(BadInputError, match=r"real3_two_modes.csv': 50 future steps, the ground truth has 30"):
        score_csv(tmp_path / "gt30.csv", REF / "real3_two_modes.csv")


@pytest.mark.parametrize("fmt", ["json", "csv"])
def test_cli_score(fmt: str, capsys):
    ref = VALUES["synth4_three_modes_far"]
    assert main(["score", str(GOLDEN / ref["gt"]), str(REF / "synth4_three_modes_far.csv"), "--format", fmt]) == 0
    out = capsys.readouterr().out
    if fmt == "json":
        got = json.loads(out)
        assert got["agents"] == 9
        _assert_metrics_equal(got["metrics"], ref["metrics"])
    else:
        rows = dict(line.split(",") for line in out.strip().splitlines()[1:])
        assert float(rows["neg_multi_log_likelihood"]) == pytest.approx(ref["metrics"]["neg_multi_log_likelihood"])
        assert float(rows["time_displace[49]"]) == pytest.approx(ref["metrics"]["time_displace"][49])
        assert float(rows["prob_true_mode[2]"]) == pytest.approx(ref["metrics"]["prob_true_mode"][2])


def test_cli_score_bad_input_exit_code(tmp_path: Path, capsys):
    assert main(["score", str(tmp_path / "gt.csv"), str(REF / "real3_single.csv")]) == 2
    assert "gt.csv" in capsys.readouterr().err
