"""Detection-noise settings built into the cache (issue 26): each family and a composition with the tracker
build, verify and load on the real scene and the synthetic sample; level-0 parts load ``none``'s bits; the
loaded occupancy is the noisy boxes' rasterisation; the same seed gives the same bytes; a bad composition in
the catalog is named."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pytest
import yaml

from lyftprep.catalog import Catalog
from lyftprep.cli import main
from lyftprep.errors import CatalogError
from lyftprep.features.config import EGO_EXTENT_M
from lyftprep.features.geometry import box_corners_world, invert_rigid, pose_matrices, transform_points
from lyftprep.features.samples import identity_block, sample_structures
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.shards.detections import noisy_rows, scene_rows, window_index
from lyftprep.shards.samples import SampleReader
from lyftprep.tracking.composition import run_setting
from tests.pipeline.conftest import real_source, write_catalog

COMPOSITION = "drop-p0.1+jitter-0.3m+tracker-lyft-10hz"
FAMILIES = ("drop-p0.1", "droprun-p0.1-3f", "droprange-20m-40m", "fp-r1", "jitter-0.3m", "yawjitter-5deg",
            "sizejitter-0.2m", "confuse", "latency-2f")  # fmt: skip
LEVEL0 = ("drop-p0", "jitter-0m")
FORMS = [(i, c) for i in ("trackfree", "trackbased", "hybrid") for c in (False, True)]


def _build(path: Path) -> Catalog:
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == []
    return Catalog.open(path)


@pytest.fixture(scope="module")
def real_catalog(real_sample_dir, tmp_path_factory) -> Catalog:
    tmp = tmp_path_factory.mktemp("detnoise-real")
    source = real_source(real_sample_dir)
    names = ["none", *LEVEL0, "drop-p0.1", "jitter-0.3m", COMPOSITION]
    return _build(write_catalog(tmp / "catalog.yaml", {"real": source}, names, features={}))


@pytest.fixture(scope="module")
def synthetic_catalog(tmp_path_factory) -> Catalog:
    tmp = tmp_path_factory.mktemp("detnoise-syn")
    source = {"syn": {"synthetic": {"scenes": 2, "seed": 0, "frames": 40}}}
    return _build(write_catalog(tmp / "catalog.yaml", source, ["none", *LEVEL0, *FAMILIES, COMPOSITION]))


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


@pytest.mark.parametrize("name", LEVEL0)
@pytest.mark.parametrize("which", ["real", "syn"])
def test_level_zero_parts_load_the_bits_of_none(name, which, request):
    cat = request.getfixturevalue("real_catalog" if which == "real" else "synthetic_catalog")
    for inputs, compact in FORMS:
        ref = SampleReader(cat, source=which, noise="none", inputs=inputs, compact=compact)
        got = SampleReader(cat, source=which, noise=name, inputs=inputs, compact=compact)
        step = 7 if which == "real" else 1
        for i in range(0, len(ref), step):
            a, b = ref[i], got[i]
            assert a.keys() == b.keys()
            bad = [k for k in a if not _equal(a[k], b[k])]
            assert bad == [], (inputs, compact, i, bad)


@pytest.mark.parametrize("which", ["real", "syn"])
def test_every_setting_loads_every_contract_key_and_changes_the_inputs_not_the_targets(which, request):
    cat = request.getfixturevalue("real_catalog" if which == "real" else "synthetic_catalog")
    names = ["drop-p0.1", "jitter-0.3m", COMPOSITION] if which == "real" else [*FAMILIES, COMPOSITION]
    for name in names:
        changed = set()
        for inputs, compact in FORMS:
            ref = SampleReader(cat, source=which, noise="none", inputs=inputs, compact=compact)
            got = SampleReader(cat, source=which, noise=name, inputs=inputs, compact=compact)
            for i in range(0, len(ref), 11):
                a, b = ref[i], got[i]
                assert a.keys() == b.keys(), name
                for k in ("targets", "targets_avail", "agents_xy", "agents_track_id", "agents_cell", "world_from_bev"):
                    assert _equal(a[k], b[k]), (name, k)
                changed |= {k for k in a if not _equal(a[k], b[k])}
        if name != "confuse":  # the sample's labels are nearly one-hot: a drawn label is mostly the row's own
            assert changed & {"image", "label_blocks"}, name  # the occupancy moves
        if name.startswith(("drop", "jitter", "latency")) or name == COMPOSITION:
            assert "history" in changed, name
        assert "targets" not in changed


def _direct_occupancy(scene, det, t: int, params) -> np.ndarray:
    """(P, H, W) occupancy of the noisy boxes of frames t … t − P + 1 passing the filter and the AV, drawn here
    with the present frame's transform (independent of the build's box lists and slots)."""
    w, h = params.raster_size_px
    wfb = pose_matrices(scene.ego_translation_m[t : t + 1, :2], scene.ego_yaw_rad[t : t + 1])[0]
    rfw = params.raster_from_bev() @ invert_rigid(wfb)
    d = det.scene
    passing = d.label_pass(params.filter_threshold)
    out = np.zeros((params.history_steps, h, w), dtype=np.uint8)
    for k in range(min(params.history_steps, t + 1)):
        f = t - k
        rows = np.arange(d.agent_offsets[f], d.agent_offsets[f + 1])
        rows = rows[passing[rows]]
        centroid = np.concatenate([scene.ego_translation_m[f : f + 1, :2], d.centroid_m[rows]])
        yaw = np.concatenate([[scene.ego_yaw_rad[f]], d.yaw_rad[rows].astype(np.float64)])
        extent = np.concatenate([[EGO_EXTENT_M], d.extent_m[rows, :2].astype(np.float64)])
        for poly in box_corners_world(centroid, yaw, extent):
            px = transform_points(poly, rfw)
            cv2.fillConvexPoly(out[k], (px * 512).astype(np.int64).astype(np.int32), 1, cv2.LINE_8, 9)
    return out


@pytest.mark.parametrize("which", ["real", "syn"])
def test_a_compositions_occupancy_is_its_noisy_boxes_rasterised(which, request, real_scene):
    cat = request.getfixturevalue("real_catalog" if which == "real" else "synthetic_catalog")
    params = cat.config.features
    setting = cat.config.setting(COMPOSITION)
    reader = SampleReader(cat, source=which, noise=COMPOSITION, inputs="trackfree")
    scenes = {0: real_scene} if which == "real" else None
    if scenes is None:
        from lyftprep.io import open_store
        from lyftprep.pipeline.inputs import resolve_inputs

        store = open_store(resolve_inputs(cat.config.cache, cat.config.sources[which], generate=False).store)
        scenes = {i: store.read_scene(i) for i in range(store.n_scenes)}
    dets = {i: run_setting(s, setting)[0] for i, s in scenes.items()}
    for i in range(0, len(reader), 13 if which == "real" else 5):
        sample = reader[i]
        t, s = sample["frame_index"], sample["scene_index"]
        expect = _direct_occupancy(scenes[s], dets[s], t, params)
        np.testing.assert_array_equal(sample["image"][3:] > 0, expect > 0, err_msg=f"sample {i}")


def test_the_window_index_is_the_identity_lookup_of_the_noisy_scene(real_catalog, real_scene):
    """Boxes' links and the agents' history computed from the table's columns equal the identity pass of the
    build's features run on the noisy scene with the tracker's identities."""
    params = real_catalog.config.features
    setting = real_catalog.config.setting(COMPOSITION)
    det, ident = run_setting(real_scene, setting)
    rows = scene_rows(real_scene, det, ident.track_id, params.filter_threshold)
    noisy = noisy_rows(real_scene, det)
    frames = np.arange(20, real_scene.n_frames - 1, 17)
    truth = sample_structures(real_scene, params, frames)
    own = sample_structures(noisy, params, frames)  # the noisy scene's own agents and boxes
    block = identity_block(noisy, ident.track_id, params, own)
    checked = 0
    for i, (st, ost) in enumerate(zip(truth, own)):
        w = window_index(rows, st.frame, params.history_steps, params.render_ego_history,
                         st.rows + real_scene.agent_row0, real_scene.track_id[st.rows])  # fmt: skip
        np.testing.assert_array_equal(w.box_link, block.sample(i).box_link)
        np.testing.assert_array_equal(w.box_step, ost.boxes.step)
        for a, r in enumerate(w.present_row):
            at = np.flatnonzero(ost.rows == r)
            if r >= 0 and at.size:
                np.testing.assert_array_equal(w.history_index[a], block.sample(i).history_index[at[0]])
                checked += 1
    assert checked > 50


def test_present_detections_count_the_agents_own_rows(real_catalog, real_scene):
    agents = real_catalog.agents(source="real", noise="drop-p0.1")
    det, _ = run_setting(real_scene, real_catalog.config.setting("drop-p0.1"))
    kept = np.zeros(real_scene.n_agents, dtype=np.int64)
    np.add.at(kept, det.source_row[det.source_row >= 0], 1)
    expect = kept[agents["agent_row"].to_numpy() - real_scene.agent_row0]
    np.testing.assert_array_equal(agents["present_detections"].to_numpy(), expect)
    assert 0 < int((expect == 0).sum()) < agents.height
    missing = agents.filter(pl.col("present_detections") == 0)
    assert missing["history_steps"].max() == 0  # no detection shown: no history (drop is not latency)


def test_the_same_seed_gives_the_same_bytes_and_another_seed_others(synthetic_catalog, tmp_path):
    names = ["none", "drop-p0.1", COMPOSITION]
    source = {"syn": {"synthetic": {"scenes": 2, "seed": 0, "frames": 40}}}

    def files(cat: Catalog, name: str) -> dict[str, bytes]:
        folder = Path(cat.config.path).parent / "cache" / "sources" / "syn" / "noise" / name
        return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.suffix in (".zip", ".parquet")}

    for d in ("a", "b"):
        (tmp_path / d).mkdir()
    again = _build(write_catalog(tmp_path / "a" / "catalog.yaml", source, names))
    for name in names[1:]:
        assert files(again, name) == files(synthetic_catalog, name), name
    doc = yaml.safe_load((tmp_path / "a" / "catalog.yaml").read_text())
    doc["noise"]["seed"] = 1
    (tmp_path / "b" / "catalog.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    other = _build(tmp_path / "b" / "catalog.yaml")
    for name in names[1:]:
        a = {k.split(".")[-2]: v for k, v in files(other, name).items()}
        b = {k.split(".")[-2]: v for k, v in files(synthetic_catalog, name).items()}
        assert a["tracks"] != b["tracks"], name


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("drop-p2+tracker-lyft-10hz", "probability 2.0 is not within [0, 1]"),
        ("tracker-lyft-10hz+drop-p0.1", "must be the last part"),
        ("drop-p0.1+tracker-nope", "unknown tracker preset"),
        ("drop-p0.1+blur-3m", "is not a detection-noise family"),
    ],
)
def test_a_bad_composition_in_the_catalog_is_named(tmp_path, name, words):
    path = write_catalog(tmp_path / "catalog.yaml", {"toy": {"synthetic": {"scenes": 1}}}, ["none", name])
    with pytest.raises(CatalogError) as err:
        load_catalog(path)
    assert repr(name) in str(err.value) and words in str(err.value)


def test_verify_checks_a_detection_settings_outputs(synthetic_catalog, tmp_path, capsys):
    root = tmp_path / "copy"
    shutil.copytree(Path(synthetic_catalog.config.path).parent, root)
    catalog = root / "catalog.yaml"
    assert main(["verify", "--catalog", str(catalog), "--noise", COMPOSITION]) == 0
    capsys.readouterr()
    folder = root / "cache" / "sources" / "syn" / "noise" / COMPOSITION
    for victim in (sorted(folder.glob("*.tracks.parquet"))[0], sorted(folder.glob("*.identity.zarr.zip"))[0]):
        data = bytearray(victim.read_bytes())
        data[len(data) // 2] ^= 0x01
        victim.write_bytes(bytes(data))
        code = main(["verify", "--catalog", str(catalog), "--noise", COMPOSITION])
        out = capsys.readouterr()
        assert code == 2 and f"FAULT {victim}" in out.out + out.err
        data[len(data) // 2] ^= 0x01
        victim.write_bytes(bytes(data))


def test_the_group_is_the_same_whether_the_static_blocks_are_read_back_or_drawn(real_catalog, real_scene, tmp_path):
    """The identity stage reads the static label blocks back when the static output is there and draws them
    otherwise (reusing one canvas): both give the same bytes."""
    from lyftprep.features.label_bits import LABEL_ARRAYS, decode_block_list
    from lyftprep.shards.arrays import ArrayGroupReader
    from lyftprep.shards.detections import write_detection_shard
    from lyftprep.shards.features import plan_shard, true_identities

    params = real_catalog.config.features
    plan = plan_shard([real_scene], params)
    truth = true_identities([real_scene], params, plan)
    det, ident = run_setting(real_scene, real_catalog.config.setting(COMPOSITION))
    noisy = [(noisy_rows(real_scene, det), scene_rows(real_scene, det, ident.track_id, params.filter_threshold))]
    static = ArrayGroupReader(real_catalog.shard_paths("real", "none")[0][0])

    def blocks(offset: int):
        got = static.read_many(LABEL_ARRAYS, offset)
        return decode_block_list(*(got[k] for k in LABEL_ARRAYS))

    args = ([real_scene], noisy, params, list(plan.structures), plan.dims, truth)
    a = write_detection_shard(str(tmp_path / "drawn.zip"), *args)
    b = write_detection_shard(str(tmp_path / "read.zip"), *args, blocks)
    assert a.equals(b)
    assert (tmp_path / "drawn.zip").read_bytes() == (tmp_path / "read.zip").read_bytes()


def test_a_built_settings_rows_score_as_the_setting_run_on_the_scene(real_catalog, real_scene):
    """``Catalog.tracks`` of a detection setting gives its stored noisy rows (one per detection, a false positive's
    ``agent_row`` -1), and ``lyftprep report --tracking-scores`` scores them: the same numbers as running the
    setting on the scene (``score_compositions``), not an error about rows per agent row."""
    from lyftprep.torch.report import tracking_scores
    from lyftprep.tracking.composition import COVERAGE_KEYS, score_compositions

    names = ["drop-p0.1", "jitter-0.3m", COMPOSITION]
    for name in names:
        det, ident = run_setting(real_scene, real_catalog.config.setting(name))
        rows = real_catalog.tracks("real", name)
        assert rows.height == det.scene.n_agents
        own = det.source_row >= 0
        assert np.array_equal(rows["agent_row"].to_numpy(), np.where(own, det.source_row + real_scene.agent_row0, -1))
        assert np.array_equal(rows["track_id"].to_numpy(), ident.track_id)
    got = tracking_scores(real_catalog, "real", names)
    fresh = {r["noise"]: r for r in score_compositions([real_scene], names, seed=real_catalog.config.noise_seed)}
    assert got["noise"].to_list() == names
    for row in got.iter_rows(named=True):
        ref = fresh[row["noise"]]
        keys = ("mota", "motp_m", "idf1", "hota", "deta", "assa", "num_switches", "num_fragmentations")
        for k in (*keys, *COVERAGE_KEYS):
            assert row[k] == pytest.approx(ref[k], rel=1e-12), (row["noise"], k)
    assert got.filter(pl.col("noise") == "drop-p0.1")["gt_detection_missing"][0] > 0
    assert got.filter(pl.col("noise") == COMPOSITION)["num_switches"][0] > 0
