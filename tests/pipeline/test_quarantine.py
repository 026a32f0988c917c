"""Bad scenes are quarantined: left out, listed everywhere (ledger, BUILD.json, index.json, catalog ls/describe,
verify, the build's last lines), never in an index or a sample; ``--strict`` keeps the old refusal (exit 2)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from lyftprep.catalog import Catalog
from lyftprep.cli import main
from lyftprep.io import write_store
from lyftprep.io.writer import scenes_to_arrays
from tests.factories import make_scene
from tests.pipeline.conftest import write_catalog

GOOD = {0, 5, 6}
# scene -> what is wrong with it (a fragment of the reason every listing must show)
BAD = {1: "is not positive", 2: "is not after the previous frame's", 3: "appears more than once", 4: "2 frame(s)"}


def _bad_store(path: Path) -> tuple[Path, dict[int, int]]:
    """Seven scenes: 0, 5, 6 good; 1 a zero extent, 2 a repeated timestamp, 3 a track id twice in a frame,
    4 too short for a sample. Returns the store and the frame of each bad value."""
    scenes = [
        make_scene(n_frames=2 if i == 4 else 30, n_tracks=6, seed=i, scene_index=i, spread_m=15.0) for i in range(7)
    ]
    arrays = scenes_to_arrays(scenes)
    f0 = arrays.scenes["frame_index_interval"][:, 0]
    frames = {1: int(f0[1]) + 4, 2: int(f0[2]) + 7, 3: int(f0[3]) + 12}
    arrays.agents["extent"][int(arrays.frames["agent_index_interval"][frames[1], 0]) + 1, 1] = 0.0
    arrays.frames["timestamp"][frames[2]] = arrays.frames["timestamp"][frames[2] - 1]
    a0 = int(arrays.frames["agent_index_interval"][frames[3], 0])
    arrays.agents["track_id"][a0 + 2] = arrays.agents["track_id"][a0]
    return Path(write_store(path, arrays)), frames


def _run(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out + out.err


def _catalog(tmp_path: Path, store: Path, name: str = "catalog.yaml", extra: dict | None = None) -> Path:
    # blocks of two scenes: [0, 1] mixes a good and a bad scene, [2, 3] is all bad, [4, 5] has a short one
    return write_catalog(
        tmp_path / name,
        {"toy": {"store": str(store), "split": "train", **(extra or {})}},
        ["none", "idswitch-p0.5-N"],
        cache=f"cache-{name}",
        scenes_per_shard=2,
    )


def _build(capsys, catalog: Path, *extra) -> tuple[int, str]:
    return _run(capsys, "build", "--catalog", catalog, "--workers", "0", "--no-progress", *extra)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("quarantine")
    store, frames = _bad_store(tmp / "data" / "scenes.zarr")
    catalog = _catalog(tmp, store)
    out = io.StringIO()  # capsys is per test
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = main(["build", "--catalog", str(catalog), "--workers", "0", "--no-progress"])
    return SimpleNamespace(tmp=tmp, store=store, frames=frames, catalog=catalog, code=code, out=out.getvalue())


def test_the_build_leaves_the_bad_scenes_out_and_exits_0(built):
    tmp, store, frames, catalog = built.tmp, built.store, built.frames, built.catalog
    code, out = built.code, built.out
    assert code == 0, out
    assert "4 scene(s) quarantined" in out and "toy 4" in out
    assert f"lyftprep catalog describe --catalog {catalog} --source toy" in out
    cache = tmp / "cache-catalog.yaml"
    ledger = [json.loads(line) for line in (cache / "ledger.jsonl").read_text().splitlines()]
    listed = {r["scene"]: r for r in ledger if r.get("kind") == "quarantine"}
    state = json.loads((cache / "BUILD.json").read_text())["quarantined"]["toy"]
    in_state = {r["scene"]: r for rs in state.values() for r in rs}
    index = json.loads((cache / "sources" / "toy" / "index" / "index.json").read_text())
    in_index = {r["scene"]: r for r in index["quarantined"]}
    for records in (listed, in_state, in_index):
        assert set(records) == set(BAD)
        for scene, fragment in BAD.items():
            r = records[scene]
            assert r["store"] == str(store) and fragment in r["reason"], r
            if scene in frames:
                assert r["frame"] == frames[scene], r
    assert in_index[3]["row"] is not None and in_index[3]["array"] == "agents"
    held = sorted(s for shard in index["shards"] for s in shard["held"])
    assert held == sorted(GOOD)  # the index records which scenes the source holds


def test_no_quarantined_scene_in_any_index_or_sample(built):
    cat = Catalog.open(built.catalog)
    for noise in ("none", "idswitch-p0.5-N"):
        samples = cat.samples("toy", noise)
        agents = cat.agents("toy", noise)
        assert set(samples["scene_index"].unique().to_list()) == GOOD
        assert set(agents["scene_index"].unique().to_list()) == GOOD
        assert samples["sample_id"].to_list() == list(range(samples.height))  # no gap where a scene was left out
        assert set(cat.tracks("toy", noise)["scene_index"].unique().to_list()) == GOOD
    records = np.load(cat.reader_records_path("toy"))
    assert set(np.unique(records["scene_index"]).tolist()) == GOOD
    from lyftprep.torch import ShardDataset

    ds = ShardDataset(cat, source="toy", noise="idswitch-p0.5-N", inputs="trackbased")
    assert len(ds) == cat.samples("toy").height
    seen = {int(ds[i]["scene_index"]) for i in range(len(ds))}
    assert seen == GOOD


def test_catalog_ls_describe_and_verify_list_them(built, capsys):
    code, out = _run(capsys, "catalog", "ls", "--catalog", built.catalog, "--format", "csv")
    assert code == 0 and "quarantined" in out.splitlines()[0]
    assert all(line.split(",")[-1] == "4" for line in out.splitlines()[1:] if line), out
    code, out = _run(capsys, "catalog", "describe", "--catalog", built.catalog, "--source", "toy")
    assert code == 0 and "4 scene(s) quarantined" in out
    for scene, fragment in BAD.items():
        assert f"scene {scene}" in out and fragment in out
    code, out = _run(capsys, "verify", "--catalog", built.catalog)
    assert code == 0 and "QUARANTINED source toy: 4 scene(s)" in out
    assert all(f"scene {s}" in out for s in BAD)


def test_a_rerun_is_a_no_op_that_still_lists_them(built, capsys):
    code, out = _build(capsys, built.catalog)
    assert code == 0 and "nothing to do" in out and "4 scene(s) quarantined" in out


def test_strict_refuses_naming_the_first_bad_scene(built, tmp_path, capsys):
    # over the lenient build's cache (its outputs are current) as on a fresh one: planning's length check first
    for cat in (built.catalog, _catalog(tmp_path, built.store, "fresh.yaml")):
        code, out = _build(capsys, cat, "--strict")
        assert code == 2 and "scene 4" in out and "2 frame(s)" in out, out
    # without the short scene, the first bad scene by index; `strict: true` in the catalog does the same
    for name, flag in (("a.yaml", ("--strict",)), ("b.yaml", ())):
        cat = _catalog(tmp_path, built.store, name, extra={"exclude_scenes": [4]})
        if not flag:
            text = cat.read_text().replace("version: 1", "version: 1\nstrict: true")
            cat.write_text(text)
        code, out = _build(capsys, cat, *flag)
        assert code == 2, out
        first = out.index("FAILED")
        assert f"scene 1, frame {built.frames[1]}" in out[first:].splitlines()[0] and "is not positive" in out, out
        assert not (tmp_path / f"cache-{name}" / "sources" / "toy" / "index" / "index.json").exists()
    # a lenient rerun of the strictly refused catalog builds it; a strict one over that cache, every output
    # current (no task meets the bad scenes again), refuses on what the lenient build recorded
    cat = _catalog(tmp_path, built.store, "a.yaml", extra={"exclude_scenes": [4]})
    assert _build(capsys, cat)[0] == 0
    code, out = _build(capsys, cat, "--strict")
    assert code == 2 and f"scene 1, frame {built.frames[1]}" in out and "is not positive" in out, out
    assert _build(capsys, cat)[0] == 0  # and the cache is as the lenient build left it


def test_inspect_stays_strict_and_lists_every_bad_scene(built, capsys):
    code, out = _run(capsys, "inspect", built.store, "--no-progress")
    assert code == 2
    bad_lines = [line for line in out.splitlines() if line.startswith("BAD SCENE")]
    values = {s: f for s, f in BAD.items() if s != 4}  # too short depends on a catalog's features: not inspect's
    assert len(bad_lines) == len(values)
    for scene, fragment in values.items():
        assert any(f"scene {scene}" in line and fragment in line for line in bad_lines), out
    assert "3 bad scene(s)" in out
    code, out = _run(capsys, "inspect", built.store, "--no-progress", "--max-scenes", "1")
    assert code == 0 and "the first 1 of 7 scenes validated" in out
    code, out = _run(capsys, "inspect", built.store, "--no-progress", "--max-scenes", "2")  # bounds validation too
    assert code == 2 and "1 bad scene(s) of 2 validated" in out


def test_a_store_without_traffic_light_faces_builds_with_a_warning(tmp_path, capsys):
    scenes = [make_scene(n_frames=30, n_tracks=6, seed=i, scene_index=i, spread_m=15.0) for i in range(2)]
    store = Path(write_store(tmp_path / "old.zarr", scenes_to_arrays(scenes)))
    shutil.rmtree(store / "traffic_light_faces")
    catalog = _catalog(tmp_path, store)
    code, out = _build(capsys, catalog)
    assert code == 0 and "warning: source toy" in out and "'traffic_light_faces' is missing" in out, out
    state = json.loads((tmp_path / "cache-catalog.yaml" / "BUILD.json").read_text())
    assert "'traffic_light_faces' is missing" in state["warnings"]["toy"][0]
    assert Catalog.open(catalog).samples("toy").height > 0


def test_quarantine_shifts_no_scene_and_fingerprints_as_an_exclusion_would(built, tmp_path):
    """A scene left out keeps every other scene's index and shard key; its block's fingerprint is that of the
    block without it (as ``exclude_scenes`` would plan it), every other block's is unchanged by it."""
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.inputs import SourceInputs
    from lyftprep.pipeline.plan import plan_source_shards

    def plan(catalog: Path, quarantined: list | None = None):
        cfg = load_catalog(catalog)
        inputs = SourceInputs(stores=(str(built.store),), map_pb=None, meta=None)
        return plan_source_shards(cfg, cfg.sources["toy"], inputs, cfg.noise, None, quarantined)

    records: list[dict] = []
    lenient = plan(built.catalog, records)
    excluded = plan(_catalog(tmp_path, built.store, "x.yaml", extra={"exclude_scenes": [4]}))
    assert [(s.key, s.scenes, s.static_fp) for s in lenient] == [(s.key, s.scenes, s.static_fp) for s in excluded]
    keys = ["scenes.s000000-000001", "scenes.s000002-000003", "scenes.s000004-000005", "scenes.s000006-000007"]
    assert [s.key for s in lenient] == keys
    assert [s.scenes for s in lenient] == [(0, 1), (2, 3), (5,), (6,)]
    assert [(r["scene"], r["shard"], r["stage"]) for r in records] == [(4, keys[2], "plan")]


def test_a_dry_run_counts_the_scenes_too_short_for_a_sample(built, tmp_path, capsys):
    code, out = _run(capsys, "build", "--catalog", _catalog(tmp_path, built.store, "dry.yaml"), "--dry-run")
    assert code == 0 and "1 scene(s) too short for a sample, left out" in out, out


def _real_copy(real_zarr: Path, path: Path, n_scenes: int = 3, frames: int = 40):
    """The real sample scene repeated ``n_scenes`` times (``frames`` each), as arrays to edit and rewrite."""
    from lyftprep.io import open_store
    from lyftprep.io.writer import StoreArrays
    from lyftprep.synth.repeat import repeat_store

    src = open_store(repeat_store(real_zarr, path.with_suffix(".src.zarr"), n_scenes, frames=frames))
    return StoreArrays(
        scenes=src.scenes.copy(),
        frames=src.read_frames(0, src.n_frames).copy(),
        agents=src.read_agents(0, src.n_agents).copy(),
        traffic_light_faces=src.read_tl_faces(0, src.n_tl_faces).copy(),
        attrs=dict(src.attrs),
    )


def test_the_real_scene_with_a_bad_copy_and_without_lights(real_sample_dir, tmp_path, capsys):
    """Copies of the real scene with its map: a bad box in copy 1 quarantines that copy only; the same store
    without ``traffic_light_faces`` builds every copy, with a warning and no lights."""
    arrays = _real_copy(real_sample_dir / "single_scene.zarr", tmp_path / "real.zarr")
    f = int(arrays.scenes["frame_index_interval"][1, 0]) + 10
    arrays.agents["extent"][int(arrays.frames["agent_index_interval"][f, 0]), 0] = -1.0
    bad = Path(write_store(tmp_path / "bad.zarr", arrays))
    no_lights = Path(write_store(tmp_path / "no_lights.zarr", arrays))
    shutil.rmtree(no_lights / "traffic_light_faces")
    maps = {"map": str(real_sample_dir / "maps" / "map_a.pb"), "meta": str(real_sample_dir / "meta.json")}
    cat = _catalog(tmp_path, bad, "real.yaml", extra=maps)
    code, out = _build(capsys, cat)
    assert code == 0 and "1 scene(s) quarantined" in out and "scene 1: extent" in out, out
    assert set(Catalog.open(cat).samples("toy")["scene_index"].unique().to_list()) == {0, 2}
    assert json.loads((tmp_path / "cache-real.yaml" / "BUILD.json").read_text())["warnings"] == {}
    # the bad value is in copy 1 of both stores: the store without lights must still quarantine it, and only it
    cat = _catalog(tmp_path, no_lights, "nolights.yaml", extra=maps)
    code, out = _build(capsys, cat)
    assert code == 0 and "'traffic_light_faces' is missing" in out and "1 scene(s) quarantined" in out, out
    samples = Catalog.open(cat).samples("toy")
    assert set(samples["scene_index"].unique().to_list()) == {0, 2}
    assert samples.height == Catalog.open(tmp_path / "real.yaml").samples("toy").height
    code, out = _run(capsys, "catalog", "describe", "--catalog", cat, "--source", "toy")
    assert code == 0 and "warning: store" in out and "'traffic_light_faces' is missing" in out
