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


def test_a_query_reads_the_two_indices_side_by_side(built):
    """No join and no sort of the whole index per query: the setting's rows stand beside the source's, row for
    row (a 10 M-row query costs a scan, BENCHMARKS.md "Scale"), and match a join on (sample_id, agent_index)."""
    cat = Catalog.open(built)
    plan = cat.query_lazy("speed_mps > 3", noise=NOISY).explain()
    assert "JOIN" not in plan and "SORT" not in plan and "HCONCAT" in plan
    agents, extra = cat.agents(noise="none").drop("history_steps", "history_switched", "noise"), cat.agents(noise=NOISY)
    idx = cat.source_index()
    nidx = cat.noise_index(idx.name, NOISY)
    from lyftprep.cache import layout

    key = f"{layout.noise_index_prefix(idx.name, NOISY)}/" + layout.part_name(
        "index", nidx["fingerprint"], "agents_noise.parquet"
    )
    noise = pl.read_parquet(cat.fs.path(key))
    joined = agents.join(noise, on=["sample_id", "agent_index"], how="left", maintain_order="left")
    assert extra.drop("noise").equals(joined)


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


POLARS_REPR = ("shape:", "│", "┆", "╞", "---", " i64", " str", " f32")


def _out(capsys, *argv: str) -> str:
    assert main(list(argv)) == 0
    return capsys.readouterr().out


def _aligned(lines: list[str]) -> bool:
    """Columns line up: where the header starts a column after its two-space gap, every row has that gap too."""
    header = lines[0]
    starts = [i for i in range(2, len(header)) if header[i - 2 : i] == "  " and header[i] != " "]
    return len(starts) > 0 and all(line[s - 2 : s] in ("  ", " ", "") for line in lines for s in starts)


def test_ls_is_a_plain_table_with_human_sizes(built, capsys):
    text = _out(capsys, "catalog", "ls", "--catalog", str(built))
    assert not any(mark in text for mark in POLARS_REPR), text
    sources, settings = text.strip().split("\n\n")
    header = ["source", "split", "built", "samples", "agents", "shards", "size", "quarantined"]
    assert sources.splitlines()[0].split() == header
    row = sources.splitlines()[1].split()
    assert row[:3] == ["toy", "train", "yes"] and row[-2] in ("kB", "MB") and row[-1] == "0"
    assert settings.splitlines()[0].split() == ["source", "noise", "built", "problem"]
    assert _aligned(settings.splitlines()[:3]) and f"toy     {NOISY}" in settings
    csv = pl.read_csv(_out(capsys, "catalog", "ls", "--catalog", str(built), "--format", "csv").encode())
    assert csv.columns[:4] == ["source", "split", "noise", "built"] and csv["source_bytes"][0] > 100_000


def test_query_and_describe_are_plain_tables(built, capsys):
    text = _out(
        capsys, "catalog", "query", "speed_mps > 1", "--catalog", str(built), "--columns", "sample_id,label,speed_mps"
    )
    lines = text.splitlines()
    assert not any(mark in text for mark in POLARS_REPR), text
    assert lines[0].split() == ["sample_id", "label", "speed_mps"] and _aligned(lines[:51])
    assert lines[-2].startswith("(") and "more row(s)" in lines[-2] and lines[-1].endswith(" rows")
    text = _out(capsys, "catalog", "describe", "--catalog", str(built))
    assert not any(mark in text for mark in POLARS_REPR), text
    assert "label  agents  percent" in text and "subset     filter" in text
