"""The catalog's tables through the public API: a defined row order whatever polars' join strategy."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from lyftprep.catalog import Catalog
from lyftprep.cli import main
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from tests.pipeline.conftest import write_catalog, write_small_store

NOISY = "idswitch-p0.5-N"


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """Six one-scene shards (enough rows for polars to pick a parallel join), two settings built."""
    root = tmp_path_factory.mktemp("catalog")
    store = write_small_store(root / "data" / "scenes.zarr", n_scenes=6)
    path = write_catalog(root / "catalog.yaml", {"toy": {"store": str(store), "split": "train"}}, ["none", NOISY])
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == []
    return path


def _is_ordered(df: pl.DataFrame) -> bool:
    return df.select(["sample_id", "agent_index"]).equals(
        df.sort(["sample_id", "agent_index"]).select(["sample_id", "agent_index"])
    )


def test_agents_and_query_have_one_defined_order(built):
    cat = Catalog.open(built)
    first = cat.agents(noise=NOISY)
    assert first.height > 1000 and _is_ordered(first)
    for _ in range(12):
        assert cat.agents(noise=NOISY).equals(first)
    q = cat.query("speed_mps > 1", noise=NOISY)
    assert q.height > 0 and _is_ordered(q)
    for _ in range(12):
        assert cat.query("speed_mps > 1", noise=NOISY).equals(q)
    assert _is_ordered(cat.scan_agents(noise="none").collect())


def test_a_query_still_pushes_its_filter_into_the_scan(built):
    plan = Catalog.open(built).query_lazy("speed_mps > 3").explain()
    scan = plan[plan.index("Parquet SCAN") :]
    assert "SELECTION" in scan and "speed_mps" in scan.split("RIGHT PLAN")[0]


def test_query_csv_is_byte_identical_between_runs(built, tmp_path, capsys):
    outs = []
    for i in range(6):
        out = tmp_path / f"q{i}.csv"
        code = main(
            ["catalog", "query", "speed_mps > 1", "--catalog", str(built), "--format", "csv", "--out", str(out)]
        )
        assert code == 0
        outs.append(out.read_bytes())
    capsys.readouterr()
    assert len(set(outs)) == 1


def test_options_after_the_subcommand_and_repeated_noise_end_to_end(built, capsys):
    assert main(["catalog", "query", "speed_mps > 3", "--catalog", str(built), "--noise", NOISY]) == 0
    assert "rows" in capsys.readouterr().out
    assert main(["--catalog", str(built), "build", "--workers", "0", "--no-progress"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert main(["build", "--dry-run", "--catalog", str(built), "--noise", "none", "--noise", NOISY]) == 0
    plan = capsys.readouterr().out
    assert "identity:none" in plan and f"identity:{NOISY}" in plan
