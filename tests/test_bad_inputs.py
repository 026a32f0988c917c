"""The bad-input corpus: every case gets a clear error naming what is at fault, CLI exit code 2, and leaves no
shard of the bad input marked complete (no manifest, no index)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from lyftprep.cli import main
from lyftprep.io import write_store
from lyftprep.io.writer import scenes_to_arrays
from lyftprep.maps.vector import VectorMap
from lyftprep.maps.writer import write_semantic_map
from tests.conftest import REAL_SAMPLE
from tests.factories import make_scene
from tests.pipeline.conftest import SMALL_FEATURES, write_catalog


def _arrays(n_scenes=3, n_frames=30):
    return scenes_to_arrays(
        [make_scene(n_frames=n_frames, n_tracks=6, seed=i, scene_index=i, spread_m=15.0) for i in range(n_scenes)]
    )


def _catalog(tmp_path: Path, store: Path, noise=("none",), extra: dict | None = None) -> Path:
    source = {"store": str(store), "split": "train", **(extra or {})}
    return write_catalog(tmp_path / "catalog.yaml", {"toy": source}, list(noise))


def _run(capsys, *argv) -> tuple[int, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out + out.err


def _build(capsys, catalog: Path, *extra) -> tuple[int, str]:
    return _run(capsys, "build", "--catalog", str(catalog), "--workers", "0", "--no-progress", *extra)


def _nothing_complete_for(cache: Path, shard: str | None = None) -> None:
    """No index; and no manifest for the bad shard (or for any shard when ``shard`` is None)."""
    src = cache / "sources" / "toy"
    assert not (src / "index" / "index.json").exists()
    for m in src.rglob("*.json") if src.exists() else []:
        assert shard is not None and shard not in str(m), m


def _store(tmp_path: Path, arrays) -> Path:
    return Path(write_store(tmp_path / "data" / "scenes.zarr", arrays))


# ---- the store -------------------------------------------------------------------------------------------
def test_truncated_chunk(tmp_path, capsys):
    store = _store(tmp_path, _arrays())
    chunk = store / "agents" / "0"
    chunk.write_bytes(chunk.read_bytes()[:200])
    code, out = _build(capsys, _catalog(tmp_path, store))
    assert code == 2
    assert "array 'agents'" in out and "could not be decoded" in out and str(store) in out
    _nothing_complete_for(tmp_path / "cache")


def test_wrong_dtype(tmp_path, capsys):
    store = _store(tmp_path, _arrays())
    meta = json.loads((store / "agents" / ".zarray").read_text())
    meta["dtype"] = [[f[0], "<f8", *f[2:]] if f[0] == "yaw" else f for f in meta["dtype"]]
    (store / "agents" / ".zarray").write_text(json.dumps(meta))
    code, out = _build(capsys, _catalog(tmp_path, store))
    assert code == 2 and "array 'agents'" in out and "wrong dtype" in out and "yaw <f8" in out
    _nothing_complete_for(tmp_path / "cache")


def test_nan_centroid(tmp_path, capsys):
    arrays = _arrays()
    f = int(arrays.scenes["frame_index_interval"][1, 0]) + 6
    row = int(arrays.frames["agent_index_interval"][f, 0])
    arrays.agents["centroid"][row] = np.nan
    code, out = _build(capsys, _catalog(tmp_path, _store(tmp_path, arrays)), "--strict")
    assert code == 2
    assert "scene 1" in out and f"frame {f}" in out and f"row {row}" in out and "non-finite centroid" in out
    _nothing_complete_for(tmp_path / "cache", shard="s000001-000001")


def _refused_by_inspect_and_build(tmp_path, capsys, arrays, shard: str, *fragments: str) -> None:
    """``inspect`` and ``build --strict`` both exit 2 naming every fragment; the bad shard is not marked complete
    (without --strict the scene is quarantined: tests/pipeline/test_quarantine.py)."""
    store = _store(tmp_path, arrays)
    for code, out in (_run(capsys, "inspect", str(store)), _build(capsys, _catalog(tmp_path, store), "--strict")):
        assert code == 2 and all(f in out for f in fragments), out
    _nothing_complete_for(tmp_path / "cache", shard=shard)


def test_box_with_a_zero_extent(tmp_path, capsys):
    arrays = _arrays()
    f = int(arrays.scenes["frame_index_interval"][2, 0]) + 4
    row = int(arrays.frames["agent_index_interval"][f, 0]) + 1
    arrays.agents["extent"][row, 1] = 0.0
    _refused_by_inspect_and_build(
        tmp_path, capsys, arrays, "s000002-000002", "scene 2", f"frame {f}", f"row {row}", "is not positive"
    )


def test_time_going_backwards_in_a_scene(tmp_path, capsys):
    arrays = _arrays()
    f = int(arrays.scenes["frame_index_interval"][1, 0]) + 7
    arrays.frames["timestamp"][f] = arrays.frames["timestamp"][f - 2]
    _refused_by_inspect_and_build(
        tmp_path, capsys, arrays, "s000001-000001", "scene 1", f"frame {f}", "is not after the previous frame's"
    )


def test_broken_intervals(tmp_path, capsys):
    arrays = _arrays()
    arrays.frames["agent_index_interval"][40, 1] -= 2
    code, out = _build(capsys, _catalog(tmp_path, _store(tmp_path, arrays)))
    assert code == 2 and "frame 41" in out and "not contiguous" in out
    _nothing_complete_for(tmp_path / "cache", shard="s000001-000001")


def test_empty_scene(tmp_path, capsys):
    arrays = _arrays(n_scenes=1)
    sc = np.zeros(2, dtype=arrays.scenes.dtype)
    sc[0] = arrays.scenes[0]
    sc[1]["frame_index_interval"] = (30, 30)
    arrays.scenes = sc
    code, out = _build(capsys, _catalog(tmp_path, _store(tmp_path, arrays)), "--strict")
    assert code == 2 and "scene 1" in out and "empty scene" in out
    _nothing_complete_for(tmp_path / "cache")


def test_scene_shorter_than_a_sample(tmp_path, capsys):
    scenes = [make_scene(n_frames=30, seed=0, scene_index=0), make_scene(n_frames=2, seed=1, scene_index=1)]
    code, out = _build(capsys, _catalog(tmp_path, _store(tmp_path, scenes_to_arrays(scenes))), "--strict")
    assert code == 2 and "scene 1" in out and "2 frame(s)" in out and "exclude_scenes" in out
    _nothing_complete_for(tmp_path / "cache")
    # and excluding it, as the message says, builds the rest
    cat = _catalog(tmp_path, tmp_path / "data" / "scenes.zarr", extra={"exclude_scenes": [1]})
    assert _build(capsys, cat)[0] == 0


def test_missing_array(tmp_path, capsys):
    store = _store(tmp_path, _arrays())
    shutil.rmtree(store / "frames")
    code, out = _build(capsys, _catalog(tmp_path, store))
    assert code == 2 and "array 'frames'" in out and "missing" in out
    _nothing_complete_for(tmp_path / "cache")


def test_duplicate_track_id_in_a_frame(tmp_path, capsys):
    arrays = _arrays()
    a0 = int(arrays.frames["agent_index_interval"][12, 0])
    arrays.agents["track_id"][a0 + 2] = arrays.agents["track_id"][a0]
    code, out = _build(capsys, _catalog(tmp_path, _store(tmp_path, arrays)), "--strict")
    assert code == 2 and "scene 0" in out and "frame 12" in out and "appears more than once" in out
    _nothing_complete_for(tmp_path / "cache", shard="s000000-000000")


def test_missing_store(tmp_path, capsys):
    code, out = _build(capsys, _catalog(tmp_path, tmp_path / "nope.zarr"))
    assert code == 2 and "nope.zarr" in out and "no such zarr store" in out


# ---- the map ---------------------------------------------------------------------------------------------
@pytest.fixture
def meta_file(tmp_path) -> Path:
    src = REAL_SAMPLE / "meta.json"
    meta = json.loads(src.read_text()) if src.is_file() else {"world_to_ecef": np.eye(4).tolist()}
    path = tmp_path / "meta.json"
    path.write_text(json.dumps({"world_to_ecef": meta["world_to_ecef"]}))
    return path


def test_corrupt_map_file(tmp_path, capsys, meta_file):
    (tmp_path / "semantic_map.pb").write_bytes(b"\x0a\xff\xff\xff garbage")
    cat = _catalog(
        tmp_path, _store(tmp_path, _arrays()), extra={"map": str(tmp_path / "semantic_map.pb"), "meta": str(meta_file)}
    )
    code, out = _build(capsys, cat)
    assert code == 2 and "semantic_map.pb" in out
    _nothing_complete_for(tmp_path / "cache")


def test_map_without_lanes(tmp_path, capsys, meta_file):
    write_semantic_map(tmp_path / "semantic_map.pb", VectorMap(world_to_ecef=np.eye(4)))
    cat = _catalog(
        tmp_path, _store(tmp_path, _arrays()), extra={"map": str(tmp_path / "semantic_map.pb"), "meta": str(meta_file)}
    )
    code, out = _build(capsys, cat)
    assert code == 2 and "semantic_map.pb" in out and "lane" in out
    _nothing_complete_for(tmp_path / "cache")


def test_bad_meta_json(tmp_path, capsys, meta_file):
    write_semantic_map(tmp_path / "semantic_map.pb", VectorMap(world_to_ecef=np.eye(4)))
    (tmp_path / "bad_meta.json").write_text(json.dumps({"world_to_ecf": [[1, 0], [0, 1]]}))
    cat = _catalog(
        tmp_path,
        _store(tmp_path, _arrays()),
        extra={"map": str(tmp_path / "semantic_map.pb"), "meta": str(tmp_path / "bad_meta.json")},
    )
    code, out = _build(capsys, cat)
    assert code == 2 and "bad_meta.json" in out and "world_to_ecef" in out
    _nothing_complete_for(tmp_path / "cache")


# ---- the catalog and the query ----------------------------------------------------------------------------
def test_bad_catalog_key(tmp_path, capsys):
    cat = _catalog(tmp_path, _store(tmp_path, _arrays()))
    doc = yaml.safe_load(cat.read_text())
    doc["sources"]["toy"]["stor"] = doc["sources"]["toy"].pop("store")
    cat.write_text(yaml.safe_dump(doc))
    code, out = _build(capsys, cat)
    assert code == 2 and "key 'sources.toy.stor'" in out and "unknown key" in out


def test_bad_catalog_value(tmp_path, capsys):
    cat = _catalog(tmp_path, _store(tmp_path, _arrays()))
    doc = yaml.safe_load(cat.read_text())
    doc["features"]["history_steps"] = "eleven"
    cat.write_text(yaml.safe_dump(doc))
    code, out = _build(capsys, cat)
    assert code == 2 and "key 'features.history_steps'" in out


def test_missing_catalog(tmp_path, capsys):
    code, out = _build(capsys, tmp_path / "nope.yaml")
    assert code == 2 and "nope.yaml" in out


def test_unknown_noise_setting(tmp_path, capsys):
    cat = _catalog(tmp_path, _store(tmp_path, _arrays()), noise=("none", "idswitch-p0.02-X"))
    code, out = _build(capsys, cat)
    assert code == 2 and "noise.settings[1]" in out and "idswitch-p0.02-X" in out
    code, out = _build(capsys, _catalog(tmp_path, tmp_path / "data" / "scenes.zarr"), "--noise", "tracker-fast")
    assert code == 2 and "tracker-fast" in out


@pytest.fixture
def built(tmp_path, capsys) -> Path:
    cat = _catalog(tmp_path, _store(tmp_path, _arrays()), noise=("none", "idswitch-p0.2-N"))
    assert _build(capsys, cat)[0] == 0
    return cat


def test_query_with_unknown_column(built, capsys):
    code, out = _run(capsys, "catalog", "--catalog", str(built), "query", "speed_mps > 3 and nn_distance < 4")
    assert code == 2 and "unknown column 'nn_distance'" in out
    code, out = _run(capsys, "catalog", "--catalog", str(built), "query", "speed_mps > 3", "--noise", "none")
    assert code == 0 and "rows" in out


def _agent_index(built: Path) -> Path:
    (path,) = (built.parent / "cache" / "sources" / "toy" / "index").glob("*.agents.parquet")
    return path


def test_unreadable_index_file(built, capsys):
    index = _agent_index(built)
    index.write_bytes(b"PAR1 not really")
    code, out = _run(capsys, "catalog", "--catalog", str(built), "query", "speed_mps > 3")
    assert code == 2 and "agents.parquet" in out
    assert f"remove '{index.parent / 'index.json'}' and run `lyftprep build --catalog {built}`" in out
    code, out = _run(capsys, "verify", "--catalog", str(built))
    assert code == 2 and "agents.parquet" in out and "FAULT" in out
    assert f"rm -r '{index.parent / 'index.json'}'" in out and f"`lyftprep build --catalog {built}`" in out


def test_a_damaged_page_found_only_when_read_names_verify(built, capsys):
    index = _agent_index(built)
    data = bytearray(index.read_bytes())
    data[100:2000] = bytes(b ^ 0xFF for b in data[100:2000])  # the footer stays readable
    index.write_bytes(bytes(data))
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--catalog", str(built))
    assert code == 2 and "agent index of source 'toy'" in out
    assert f"run `lyftprep verify --catalog {built}` to find the damaged folder" in out


def test_not_built_names_the_build_command(tmp_path, capsys):
    cat = _catalog(tmp_path, _store(tmp_path, _arrays()))
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--catalog", str(cat))
    assert code == 2 and f"source 'toy' (cache '{tmp_path / 'cache'}'): not built yet" in out
    assert f"run `lyftprep build --catalog {cat}`" in out
    other = tmp_path / "elsewhere"
    code, out = _run(capsys, "catalog", "describe", "--catalog", str(cat), "--cache", str(other))
    assert code == 2 and f"run `lyftprep build --catalog {cat} --cache {other}`" in out


def test_a_setting_not_built_names_the_build_command(built, capsys):
    doc = yaml.safe_load(built.read_text())
    doc["noise"]["settings"].append("idswitch-p0.1-1")
    built.write_text(yaml.safe_dump(doc))
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--noise", "idswitch-p0.1-1", "--catalog", str(built))
    assert code == 2 and "source 'toy', noise setting 'idswitch-p0.1-1': not built yet" in out
    assert f"run `lyftprep build --catalog {built} --noise idswitch-p0.1-1`" in out


def test_stale_indices_name_the_build_command(built, capsys):
    doc = yaml.safe_load(built.read_text())
    doc["noise"]["seed"] = 7
    built.write_text(yaml.safe_dump(doc))
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--noise", "idswitch-p0.2-N", "--catalog", str(built))
    assert code == 2 and "noise setting 'idswitch-p0.2-N': stale" in out
    assert f"run `lyftprep build --catalog {built} --noise idswitch-p0.2-N`" in out
    doc["features"]["history_steps"] = 5
    built.write_text(yaml.safe_dump(doc))
    code, out = _run(capsys, "catalog", "ls", "--catalog", str(built))
    assert code == 0 and "stale: built with other feature parameters" in out
    code, out = _run(capsys, "catalog", "describe", "--catalog", str(built))
    assert code == 2 and f"than the catalog declares; run `lyftprep build --catalog {built}`" in out


def test_unreadable_index_json_names_the_file_and_the_fix(built, capsys):
    folder = built.parent / "cache" / "sources" / "toy" / "noise_index" / "idswitch-p0.2-N"
    (folder / "index.json").write_text("{not json")
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--noise", "idswitch-p0.2-N", "--catalog", str(built))
    assert code == 2 and f"index file '{folder / 'index.json'}': unreadable" in out
    assert f"remove '{folder / 'index.json'}' and run `lyftprep build --catalog {built}`" in out


def test_query_output_options_name_the_fix(built, capsys):
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--catalog", str(built), "--columns", "speed,label")
    assert code == 2 and "option --columns 'speed,label'" in out and "unknown column(s) ['speed']" in out
    assert "columns: sample_id, store_index, scene_index" in out
    code, out = _run(capsys, "catalog", "query", "speed_mps > 3", "--catalog", str(built), "--format", "parquet")
    assert code == 2 and "option --format parquet: needs --out FILE" in out


def test_several_sources_need_source(tmp_path, capsys):
    store = _store(tmp_path, _arrays())
    cat = write_catalog(tmp_path / "two.yaml", {"a": {"store": str(store)}, "b": {"store": str(store)}}, ["none"])
    code, out = _run(capsys, "catalog", "describe", "--catalog", str(cat))
    assert code == 2 and "several sources (a, b): choose one with --source NAME" in out


def test_unreadable_shard_file(built, capsys):
    from lyftprep.catalog import Catalog
    from lyftprep.errors import CacheError
    from lyftprep.shards.samples import SampleReader

    (first,) = (built.parent / "cache" / "sources" / "toy" / "static").glob("*.s000000-*.features.zarr.zip")
    first.write_bytes(first.read_bytes()[:-7])
    code, out = _run(capsys, "verify", "--catalog", str(built))
    assert code == 2 and f"FAULT {first}: size" in out
    reader = SampleReader(Catalog.open(built), with_map=False)
    with pytest.raises(CacheError, match=r"features\.zarr\.zip.*truncated"):
        reader[0]


def test_small_features_sanity():
    assert SMALL_FEATURES["raster_size_px"] == [128, 128]
