"""The CLI's commands as CONTRACT.md writes them (in-process, fast settings)."""

from __future__ import annotations

import shutil
from pathlib import Path

import polars as pl
import pytest
import yaml

from lyftprep.cli import COMMANDS, build_parser, main
from tests.pipeline.conftest import write_small_store


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out + out.err


def _run_exit(capsys, argv) -> tuple[int, str]:
    """(exit code, output) of a command line argparse itself refuses."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out + out.err


def test_every_contract_command_exists_with_help(capsys):
    names = {c for c, _ in COMMANDS}
    assert names >= {"synth", "inspect", "init", "build", "catalog", "verify", "render", "train", "evaluate", "report"}
    parser = build_parser()
    for name in names:
        try:
            parser.parse_args([name, "--help"])
        except SystemExit as exc:
            assert exc.code == 0
        assert "usage: lyftprep" in capsys.readouterr().out


def _dataset_dir(tmp_path: Path, real_sample_dir: Path | None = None) -> Path:
    """A folder in the real dataset's layout: scenes/*.zarr, semantic_map/semantic_map.pb, meta.json."""
    root = tmp_path / "lyft"
    write_small_store(root / "scenes" / "train.zarr", n_scenes=2)
    write_small_store(root / "scenes" / "validate.zarr", n_scenes=1, seed=5)
    (root / "semantic_map").mkdir(parents=True)
    import numpy as np

    from lyftprep.maps.vector import Lane, VectorMap
    from lyftprep.maps.writer import write_semantic_map

    w2e = np.array(
        [
            [0.846617444, 0.323463078, -0.422623402, -2698767.44],
            [-0.532201938, 0.514559352, -0.672301845, -4293151.58],
            [0.0, 0.794103464, 0.6077826, 3855164.76],
            [0, 0, 0, 1.0],
        ]
    )
    lane = Lane("l0", np.array([[90.0, -40.0, 0], [140.0, -35.0, 0]]), np.array([[90.0, -44.0, 0], [140.0, -39.0, 0]]))
    write_semantic_map(root / "semantic_map" / "semantic_map.pb", VectorMap(lanes=[lane], world_to_ecef=w2e))
    import json

    (root / "meta.json").write_text(json.dumps({"world_to_ecef": w2e.tolist()}))
    return root


def test_init_writes_a_catalog_for_the_real_layout(tmp_path, capsys):
    root = _dataset_dir(tmp_path)
    out = tmp_path / "lyft.yaml"
    code, text = _run(capsys, "init", str(root), "--out", str(out))
    assert code == 0, text
    doc = yaml.safe_load(out.read_text())
    assert set(doc["sources"]) == {"train", "validate"}
    assert doc["sources"]["validate"]["split"] == "validation"
    assert doc["sources"]["train"]["map"].endswith("semantic_map.pb")
    assert {"none", "tracker-lyft-10hz", "idswitch-p0.01-N"} <= set(doc["noise"]["settings"])
    code, text = _run(capsys, "init", str(root), "--out", str(out))
    assert code == 2 and "exists" in text
    # one store: the source takes --name
    shutil.rmtree(root / "scenes" / "validate.zarr")
    code, _ = _run(capsys, "init", str(root), "--out", str(tmp_path / "one.yaml"), "--name", "lyft")
    assert code == 0 and set(yaml.safe_load((tmp_path / "one.yaml").read_text())["sources"]) == {"lyft"}


def test_dry_run_build_catalog_and_verify(tmp_path, capsys):
    root = _dataset_dir(tmp_path)
    out = tmp_path / "lyft.yaml"
    assert _run(capsys, "init", str(root), "--out", str(out))[0] == 0
    doc = yaml.safe_load(out.read_text())
    doc["features"].update(
        raster_size_px=[128, 128], pixel_size_m=0.5, output_grid=32, history_steps=6, future_steps=10
    )
    doc["noise"]["settings"] = ["none", "idswitch-p0.2-2"]
    out.write_text(yaml.safe_dump(doc))
    code, text = _run(capsys, "build", "--catalog", str(out), "--dry-run")
    assert code == 0 and "static" in text and "of" in text and "MB to write" in text
    assert not (tmp_path / ".lyftprep").exists()  # a dry run writes nothing
    code, text = _run(capsys, "build", "--catalog", str(out), "--workers", "0", "--no-progress")
    assert code == 0, text
    code, text = _run(capsys, "build", "--catalog", str(out), "--workers", "0", "--no-progress")
    assert code == 0 and "nothing to do" in text
    code, text = _run(capsys, "catalog", "--catalog", str(out), "ls")
    assert code == 0 and "train" in text and "validate" in text and "idswitch-p0.2-2" in text
    code, text = _run(capsys, "catalog", "--catalog", str(out), "describe", "--source", "train")
    assert code == 0 and "samples" in text
    csv = tmp_path / "q.csv"
    code, text = _run(
        capsys,
        "catalog",
        "--catalog",
        str(out),
        "query",
        "speed_mps > 1",
        "--source",
        "train",
        "--noise",
        "idswitch-p0.2-2",
        "--format",
        "csv",
        "--out",
        str(csv),
    )
    assert code == 0
    rows = pl.read_csv(csv)
    assert rows.height > 0 and (rows["speed_mps"] > 1).all()
    pq = tmp_path / "q.parquet"
    code, _ = _run(
        capsys,
        "catalog",
        "--catalog",
        str(out),
        "query",
        "nn_dist_m < 10",
        "--source",
        "validate",
        "--format",
        "parquet",
        "--out",
        str(pq),
        "--columns",
        "sample_id,track_id,nn_dist_m",
    )
    assert code == 0 and pl.read_parquet(pq).columns == ["sample_id", "track_id", "nn_dist_m"]
    code, text = _run(capsys, "verify", "--catalog", str(out))
    assert code == 0 and "0 fault(s)" in text
    code, text = _run(
        capsys, "render", "--catalog", str(out), "--source", "train", "--frame", "10", "--out", str(tmp_path / "r.png")
    )
    assert code == 0 and (tmp_path / "r.png").stat().st_size > 1000


# ---- options placement and repeated options (CONTRACT.md: before or after a subcommand; --noise accumulates) ----
CATALOG_COMMANDS = (
    ["build"],
    ["catalog", "ls"],
    ["catalog", "describe"],
    ["catalog", "query", "speed_mps > 3"],
    ["verify"],
    ["render"],
    ["train"],
    ["evaluate", "run/last.pt"],
    ["report", "results.csv"],
)


def test_catalog_and_cache_before_or_after_every_subcommand():
    from lyftprep.cli import parse_args

    opts = ["--catalog", "lyft.yaml", "--cache", "/data/cache"]
    for argv in CATALOG_COMMANDS:
        before, after = parse_args([*opts, *argv]), parse_args([*argv, *opts])
        for args in (before, after):
            assert (args.catalog, args.cache) == ("lyft.yaml", "/data/cache"), argv
        mixed = parse_args(["--catalog", "lyft.yaml", *argv, "--cache", "/data/cache"])
        assert (mixed.catalog, mixed.cache) == ("lyft.yaml", "/data/cache"), argv
    assert parse_args(["--cache", "c", "init", "data"]).cache == "c"
    assert parse_args(["init", "data", "--cache", "c"]).cache == "c"


def test_each_command_keeps_its_own_defaults():
    from lyftprep.cli import parse_args

    assert (parse_args(["build"]).catalog, parse_args(["build"]).cache) == ("catalog.yaml", None)
    assert parse_args(["catalog", "query", "x > 1"]).catalog == "catalog.yaml"
    assert parse_args(["evaluate", "run"]).catalog is None  # the checkpoint's catalog
    assert parse_args(["train"]).catalog is None  # the config file's
    assert parse_args(["init", "data"]).cache == ".lyftprep/cache"


def test_shared_options_a_command_does_not_take_are_refused(capsys):
    for argv in (["--catalog", "x.yaml", "inspect", "s.zarr"], ["--cache", "c", "synth", "--out", "d"]):
        code, text = _run_exit(capsys, argv)
        assert code == 2 and "does not apply to `lyftprep" in text


def test_repeated_noise_accumulates_where_several_are_taken():
    from lyftprep.cli import parse_args
    from lyftprep.cli.common import noise_list

    for argv in (["build"], ["verify"], ["evaluate", "run"]):
        assert noise_list(parse_args([*argv, "--noise", "a", "--noise", "b"]).noise) == ["a", "b"], argv
        assert noise_list(parse_args([*argv, "--noise", "a", "b", "--noise", "c"]).noise) == ["a", "b", "c"]
        assert noise_list(parse_args([*argv, "--noise", "a", "--noise", "a"]).noise) == ["a"]
    assert noise_list(parse_args(["build"]).noise) is None  # every setting
    assert noise_list(parse_args(["evaluate", "run"]).noise, default=["none"]) == ["none"]


def test_repeated_noise_is_refused_where_one_is_taken(capsys):
    from lyftprep.cli import parse_args

    for argv in (["catalog", "query", "x > 1"], ["catalog", "describe"], ["train"]):
        code, text = _run_exit(capsys, [*argv, "--noise", "none", "--noise", "idswitch-p0.02-N"])
        assert code == 2 and "--noise given twice (none and idswitch-p0.02-N)" in text, argv
    assert parse_args(["catalog", "query", "x > 1", "--noise", "n1"]).noise == "n1"
    assert parse_args(["train", "--noise", "n1"]).opt_noise == "n1"
