"""The evaluation protocol on hand-made batches, the agent accounting, and the refusal to score training data."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import torch

from lyftprep.cli import main
from lyftprep.errors import BadInputError
from lyftprep.pipeline.config import load_catalog
from lyftprep.torch.evaluate import evaluate, score_batch, summarise
from lyftprep.torch.protocol import SCORED, SHARED_CELL, SHORT_FUTURE, agent_status, scoring_source, source_origin
from lyftprep.torch.train import train
from tests.torch.test_train import _cfg, _quiet

H = 3


def _hand_made_batch() -> tuple[torch.Tensor, dict]:
    """One sample, H = 3, four agent slots, all headings +x (AT = Δx, CT = Δy), true offsets 0:

    0 owns its cell, full future; errors (1, 0), (2, 0), (0, 3).
    1 owns its cell, future truncated after step 2; errors (1, 0), (4, 0), (9, 9) (step 3 absent).
    2 shares agent 0's cell (rank 1), full future.
    3 padding.
    """
    pred = torch.zeros(1, 4, H, 2)
    pred[0, 0] = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    pred[0, 1] = torch.tensor([[1.0, 0.0], [4.0, 0.0], [9.0, 9.0]])
    pred[0, 2] = 7.0
    batch = {
        "targets": torch.zeros(1, 4, H, 2),
        "targets_yaw": torch.zeros(1, 4, H),
        "targets_avail": torch.tensor([[[True] * 3, [True, True, False], [True] * 3, [False] * 3]]),
        "agents_cell_rank": torch.tensor([[0, 0, 1, 0]]),
        "agents_mask": torch.tensor([[True, True, True, False]]),
    }
    return pred, batch


def test_fde_at_step_h_on_a_hand_made_batch():
    pred, batch = _hand_made_batch()
    m = score_batch(pred, batch, "paper")
    assert m["agent_index"].tolist() == [0, 1, 2]  # padding is no agent
    assert float(m["fde"][0]) == pytest.approx(3.0)  # ‖(0, 3)‖ at step H, not the mean (2) nor step 1
    assert float(m["ade"][0]) == pytest.approx((1.0 + 2.0 + 3.0) / 3)
    assert float(m["at"][0]) == pytest.approx((1.0 + 2.0 + 0.0) / 3)
    assert float(m["ct"][0]) == pytest.approx((0.0 + 0.0 + 3.0) / 3)
    assert m["steps"][0] == H and m["future_steps"].tolist() == [3, 2, 3]


def test_truncated_future_excluded_under_paper_included_under_available():
    pred, batch = _hand_made_batch()
    paper = score_batch(pred, batch, "paper")
    assert paper["status"].tolist() == [SCORED, SHORT_FUTURE, SHARED_CELL]
    assert all(math.isnan(float(paper[k][1])) for k in ("at", "ct", "ade", "fde"))
    available = score_batch(pred, batch, "available")
    assert available["status"].tolist() == [SCORED, SCORED, SHARED_CELL]
    assert float(available["fde"][1]) == pytest.approx(4.0)  # its last available step (2), not step 3's 9√2
    assert float(available["ade"][1]) == pytest.approx(2.5)
    assert float(available["steps"][1]) == 2
    # the full-future agent scores the same under both
    for k in ("at", "ct", "ade", "fde"):
        assert float(available[k][0]) == pytest.approx(float(paper[k][0]))


def test_an_agent_without_any_future_is_dropped_under_both():
    _, batch = _hand_made_batch()
    batch["targets_avail"][0, 1] = False
    for protocol in ("paper", "available"):
        assert agent_status(batch, protocol)[0, :3].tolist() == [SCORED, SHORT_FUTURE, SHARED_CELL]


def test_summary_counts_every_agent_per_subset():
    agents = pl.DataFrame(
        {
            "status": ["scored", "scored", "shared_cell", "short_future", "shared_cell"],
            "at": [1.0, 3.0, None, None, None],
            "ct": [0.0, 2.0, None, None, None],
            "ade": [1.0, 3.0, None, None, None],
            "fde": [2.0, 4.0, None, None, None],
            "subset_fast": [True, False, True, True, False],
        }
    )
    rows = {r["subset"]: r for r in summarise(agents, ["all", "fast"])}
    cols = ("agents", "dropped_shared_cell", "dropped_short_future")
    counts = {k: tuple(r[c] for c in cols) for k, r in rows.items()}
    assert counts == {"all": (2, 2, 1), "fast": (1, 1, 1)}
    assert rows["all"]["ADE"] == pytest.approx(2.0) and rows["all"]["FDE"] == pytest.approx(3.0)
    assert rows["fast"]["ADE"] == pytest.approx(1.0)


PAIR = """\
version: 1
cache: cache
sources:
  train: {synthetic: {scenes: 2, seed: 0}, split: train}
  validate: {synthetic: {scenes: 1, seed: 1}, split: validation}
"""
SAME_DATA = PAIR + "  again: {synthetic: {scenes: 1, seed: 0}, split: validation}\n"


def test_scoring_source_refuses_the_training_source(tmp_path):
    path = tmp_path / "catalog.yaml"
    path.write_text(PAIR)
    cfg = load_catalog(path)
    trained = (str(path), "train", source_origin(cfg.source("train")))
    assert scoring_source(cfg, trained, None, False) == "validate"  # the only validation source
    assert scoring_source(cfg, trained, "validate", False) == "validate"
    with pytest.raises(BadInputError) as exc:
        scoring_source(cfg, trained, "train", False)
    text = str(exc.value)
    assert "'train'" in text and "--allow-train-source" in text and "training data" in text
    assert scoring_source(cfg, trained, "train", True) == "train"


def test_scoring_source_refuses_the_same_data_under_another_name(tmp_path):
    path = tmp_path / "catalog.yaml"
    path.write_text(SAME_DATA)
    cfg = load_catalog(path)
    trained = (str(path), "train", source_origin(cfg.source("train")))
    with pytest.raises(BadInputError, match=r"'again'.*'train'.*synthetic seed 0"):
        scoring_source(cfg, trained, "again", False)
    with pytest.raises(BadInputError, match="2 validation-split sources"):
        scoring_source(cfg, trained, None, False)  # which one is not guessed


@pytest.fixture(scope="module")
def tiny_checkpoint(small_catalog_path, tmp_path_factory) -> str:
    """A one-iteration model trained on the test catalog's only source."""
    out = tmp_path_factory.mktemp("eval-model")
    train(_cfg(small_catalog_path, str(out), max_steps=1), log=_quiet)
    return str(out / "last.pt")


def test_evaluate_refuses_to_score_the_training_source(tiny_checkpoint, capsys):
    ckpt = tiny_checkpoint
    with pytest.raises(BadInputError, match=r"'syn'.*--allow-train-source"):
        evaluate(ckpt, ["none"], {"all": None}, source="syn", log=_quiet)
    with pytest.raises(BadInputError, match="0 validation-split sources"):
        evaluate(ckpt, ["none"], {"all": None}, log=_quiet)  # the test catalog has no validation source
    assert main(["evaluate", ckpt, "--source", "syn"]) == 2
    assert "--allow-train-source" in capsys.readouterr().err
    assert main(["evaluate", ckpt, "--allow-train-source", "--protocol", "best"]) == 2
    assert "unknown protocol" in capsys.readouterr().err
    df = evaluate(ckpt, ["none"], {"all": None}, allow_train_source=True, log=_quiet)
    row = df.row(0, named=True)
    assert row["source"] == "syn" and row["protocol"] == "paper" and row["horizon_steps"] == 10


def test_protocols_account_for_the_same_agents(tiny_checkpoint):
    """Under either protocol scored + dropped is every agent; ``paper`` moves the short futures out of scored."""
    kw = dict(allow_train_source=True, log=_quiet)
    rows = {p: evaluate(tiny_checkpoint, ["none"], None, protocol=p, **kw) for p in ("paper", "available")}
    total = {p: df["agents"] + df["dropped_shared_cell"] + df["dropped_short_future"] for p, df in rows.items()}
    assert total["paper"].to_list() == total["available"].to_list()
    paper_all, avail_all = (rows[p].filter(pl.col("subset") == "all").row(0, named=True) for p in rows)
    assert paper_all["dropped_shared_cell"] == avail_all["dropped_shared_cell"]  # the cell rule is the same
    assert paper_all["dropped_short_future"] > avail_all["dropped_short_future"]
    assert paper_all["agents"] < avail_all["agents"]
    assert np.isfinite(paper_all["FDE"])
