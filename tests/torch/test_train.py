"""Training, resume, evaluation and report through the Python API and the CLI."""

from __future__ import annotations

import os

import polars as pl
import pytest
import torch

from lyftprep.cli import main
from lyftprep.errors import BadInputError
from lyftprep.torch.config import TrainConfig, load_train_config
from lyftprep.torch.train import load_checkpoint, train
from tests.torch.conftest import NOISY


def _cfg(catalog: str, out: str, **kw) -> TrainConfig:
    base = dict(
        out=out,
        catalog=catalog,
        source="syn",
        inputs="trackfree",
        backbone="tiny",
        width=8,
        blocks=1,
        head_channels=16,
        lstm_hidden=8,
        batch_size=4,
        epochs=3,
        lr=1e-3,
        checkpoint_every=0,
        log_every=0,
        threads=1,
    )
    base.update(kw)
    return TrainConfig(**base)


def _quiet(*_a, **_k) -> None:
    pass


@pytest.mark.parametrize("inputs", ["trackfree", "hybrid"])
def test_resume_mid_epoch_is_exact(small_catalog_path, tmp_path, inputs):
    """6 iterations straight == 4, stop, resume for 2 more (weights, optimizer, sampler position)."""
    straight = train(_cfg(small_catalog_path, str(tmp_path / "a"), inputs=inputs, max_steps=6), log=_quiet)
    first = train(_cfg(small_catalog_path, str(tmp_path / "b"), inputs=inputs, max_steps=4), log=_quiet)
    assert first.steps == 4
    mid = load_checkpoint(tmp_path / "b" / "last.pt")
    assert mid["sampler"]["consumed"] == 16 and mid["sampler"]["epoch"] == 0
    resumed = train(_cfg(small_catalog_path, str(tmp_path / "b"), inputs=inputs, max_steps=6), log=_quiet)
    assert resumed.resumed_from == 4 and resumed.steps == straight.steps == 6
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["sampler"] == b["sampler"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["last_loss"] == b["last_loss"]


def test_resume_across_an_epoch_boundary(small_catalog_path, tmp_path):
    # 76 samples, batch 4 → 19 iterations per epoch
    s = train(_cfg(small_catalog_path, str(tmp_path / "r"), max_steps=21), log=_quiet)
    state = load_checkpoint(tmp_path / "r" / "last.pt")
    assert s.steps == 21 and state["sampler"]["epoch"] == 1 and state["sampler"]["consumed"] == 8
    log_rows = pl.read_csv(tmp_path / "r" / "train_log.csv")
    assert log_rows["epoch"].to_list() == [0] * 19 + [1] * 2


def test_resume_refuses_a_changed_config(small_catalog_path, tmp_path):
    train(_cfg(small_catalog_path, str(tmp_path / "c"), max_steps=1), log=_quiet)
    with pytest.raises(BadInputError, match="'lr'"):
        train(_cfg(small_catalog_path, str(tmp_path / "c"), max_steps=2, lr=5e-4), log=_quiet)


def test_config_file_errors_name_the_key(tmp_path):
    bad = tmp_path / "train.yaml"
    bad.write_text("train:\n  batch_sise: 4\n")
    with pytest.raises(BadInputError, match="batch_sise") as exc:
        load_train_config(bad)
    assert str(bad) in str(exc.value)
    bad.write_text("train:\n  epochs: two\n")
    with pytest.raises(BadInputError, match="'epochs'"):
        load_train_config(bad)


def test_cli_train_evaluate_report(small_catalog_path, tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tmp_path / "train.yaml"
    cfg.write_text(
        f"train:\n  catalog: {small_catalog_path}\n  source: syn\n  inputs: trackbased\n  compact: true\n"
        "  backbone: tiny\n  width: 8\n  blocks: 1\n  head_channels: 16\n  batch_size: 4\n  max_steps: 3\n"
        "  log_every: 0\n  threads: 1\n"
    )
    assert main(["train", "--config", str(cfg), "--out", str(out)]) == 0
    assert "3 iterations" in capsys.readouterr().out
    csv = tmp_path / "eval.csv"
    # the test catalog has one source: scoring the training data must be asked for
    own = ["--allow-train-source"]
    pa = str(tmp_path / "pa")
    assert main(["evaluate", str(out), "--noise", "none", NOISY, "--out", str(csv), "--per-agent", pa, *own]) == 0
    df = pl.read_csv(csv)
    assert df.height == 2 * 4 and set(df["subset"]) == {"all", "fast", "dense", "non-dense"}
    assert set(df["protocol"]) == {"paper"}
    allrow = df.filter((pl.col("noise") == "none") & (pl.col("subset") == "all")).row(0, named=True)
    per_agent = pl.read_parquet(tmp_path / "pa" / "none.parquet")  # every agent, with its status
    counts = dict(per_agent["status"].value_counts().iter_rows())
    assert allrow["agents"] == counts["scored"] > 0
    assert allrow["dropped_shared_cell"] == counts.get("shared_cell", 0)
    assert allrow["dropped_short_future"] == counts.get("short_future", 0)
    scored = per_agent.filter(pl.col("status") == "scored")
    assert allrow["ADE"] == pytest.approx(scored["ade"].mean())
    assert scored["steps"].min() == scored["future_steps"].min() == 10  # the paper's protocol: all H steps
    fast = df.filter((pl.col("noise") == "none") & (pl.col("subset") == "fast")).row(0, named=True)
    assert fast["agents"] == scored["subset_fast"].sum()
    # the same model on dense images scores the same (compact and dense inputs are equal)
    csv2 = tmp_path / "eval_dense.csv"
    assert main(["evaluate", str(out / "last.pt"), "--dense", "--subset", "all", "--out", str(csv2), *own]) == 0
    assert pl.read_csv(csv2)["ADE"][0] == pytest.approx(allrow["ADE"], rel=1e-6)
    capsys.readouterr()
    img = tmp_path / "img"
    html = ["--html", str(tmp_path / "r.html")]
    assert main(["report", str(csv), "--out-dir", str(img), "--markdown", str(tmp_path / "r.md"), *html]) == 0
    text = (tmp_path / "r.md").read_text()
    page = (tmp_path / "r.html").read_text()  # the same tables, the figures embedded
    assert page.count("<table>") == text.count("\n|---") > 0 and "data:image/png;base64," in page
    assert "Noise-free comparison" in text and "track-based CNN" in text
    assert "Protocol `paper`" in text and "dropped: shared cell" in text
    assert os.path.exists(img / "study_subsets.png")


def test_cli_bad_input_exits_2(small_catalog_path, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err
    rc = main(["train", "--catalog", small_catalog_path, "--source", "syn", "--model", "lstm", "--out", str(tmp_path)])
    assert rc == 2
    assert "inputs" in capsys.readouterr().err
    bad_csv = tmp_path / "x.csv"
    bad_csv.write_text("a,b\n1,2\n")
    assert main(["report", str(bad_csv)]) == 2
    assert "missing column" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["shard", "torch"])
def test_loader_workers_train_the_same_model(small_catalog_path, tmp_path, kind):
    """Persistent forkserver workers across an epoch boundary give the in-process run's weights exactly."""
    train(_cfg(small_catalog_path, str(tmp_path / "w0"), max_steps=21, workers=0), log=_quiet)
    train(_cfg(small_catalog_path, str(tmp_path / "w1"), max_steps=21, workers=2, loader=kind), log=_quiet)
    a = load_checkpoint(tmp_path / "w0" / "last.pt")
    b = load_checkpoint(tmp_path / "w1" / "last.pt")
    assert a["sampler"] == b["sampler"] and a["sampler"]["epoch"] == 1
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


class _RunsCode:
    """A pickled object whose loading would create ``marker`` (what a malicious checkpoint does)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_checkpoint_holding_a_pickled_object_is_refused_unrun(small_catalog_path, tmp_path, capsys):
    train(_cfg(small_catalog_path, str(tmp_path / "ok"), max_steps=1), log=_quiet)
    state = load_checkpoint(tmp_path / "ok" / "last.pt")  # a normal checkpoint loads (weights_only=True)
    marker = tmp_path / "code-ran"
    state["extra"] = _RunsCode(str(marker))
    evil = tmp_path / "evil.pt"
    torch.save(state, evil)
    with pytest.raises(BadInputError, match="refused: it holds pickled objects") as exc:
        load_checkpoint(evil)
    assert str(evil) in str(exc.value) and not marker.exists()
    assert main(["evaluate", str(evil)]) == 2
    err = capsys.readouterr().err
    assert "evil.pt" in err and "could run code" in err and not marker.exists()


def test_only_plain_data_is_saved(tmp_path):
    from lyftprep.torch.train import save_checkpoint

    with pytest.raises(TypeError, match=r"checkpoint\['config'\]\['out'\] is a PosixPath"):
        save_checkpoint(tmp_path / "x.pt", {"version": 1, "model": {}, "config": {"out": tmp_path}})
    assert not (tmp_path / "x.pt").exists()
