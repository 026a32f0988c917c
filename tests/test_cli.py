"""The CLI's commands as CONTRACT.md writes them (in-process, fast settings)."""

from __future__ import annotations

import shutil
from pathlib import Path

import polars as pl
import yaml

from lyftprep.cli import COMMANDS, build_parser, main
from tests.pipeline.conftest import write_small_store


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out + out.err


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
