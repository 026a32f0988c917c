"""generate_dataset: valid l5kit stores, a readable map and meta, determinism, scene independence, density."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lyftprep.inspect import nearest_neighbour_m
from lyftprep.io import open_store
from lyftprep.io.store_validation import validate_store
from lyftprep.maps.reader import read_meta, read_semantic_map
from lyftprep.synth import generate_dataset, generate_scenes, network_for_seed
from lyftprep.synth.world import SceneParams


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_output_passes_validation_and_has_the_contents(small_dataset):
    store = open_store(small_dataset["scenes"])
    validate_store(store)
    assert store.n_scenes == 2 and store.n_frames == 80
    assert store.n_agents > 1000
    s = store.read_scene(1)
    assert s.n_frames == 40
    dt_ms = np.diff(s.timestamp_ns) / 1e6
    assert dt_ms.min() > 99.0 and dt_ms.max() < 101.0
    assert np.allclose(np.linalg.det(s.ego_rotation), 1.0)
    assert 255.0 < s.ego_translation_m[:, 2].min() and s.ego_translation_m[:, 2].max() < 290.0


def test_map_and_meta_read_back(small_dataset):
    w2e = read_meta(small_dataset["meta"])
    vmap = read_semantic_map(small_dataset["map"], w2e)
    assert len(vmap.lanes) > 300 and len(vmap.crosswalks) > 10 and len(vmap.traffic_lights) > 10
    assert len(vmap.faces) == 3 * len(vmap.traffic_lights)
    face_ids = {f.id for f in vmap.faces}
    s = open_store(small_dataset["scenes"]).read_scene(0)
    assert set(s.tl_face_id.tolist()) <= face_ids
    # the agents and the AV are where the map is
    lo, hi = vmap.bounds_m()
    xy = s.ego_translation_m[:, :2]
    assert np.all((xy > lo - 5) & (xy < hi + 5))
    assert json.loads(small_dataset["meta"].read_text())["world_to_ecef"] == np.asarray(vmap.world_to_ecef).tolist()


@pytest.mark.slow
def test_byte_identical_for_the_same_arguments(tmp_path):
    a = generate_dataset(tmp_path / "a", n_scenes=2, seed=11, n_frames=30)
    generate_dataset(tmp_path / "b", n_scenes=2, seed=11, n_frames=30)
    fa, fb = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert fa.keys() == fb.keys() and fa == fb
    c = generate_dataset(tmp_path / "c", n_scenes=2, seed=12, n_frames=30)
    assert c["map"].read_bytes() != a["map"].read_bytes()


def test_scene_k_does_not_depend_on_how_many_scenes(net):
    params = SceneParams(n_frames=30)
    one = generate_scenes(net, 0, [1], params)[0]
    two = generate_scenes(net, 0, range(2), params)[1]
    for name in ("timestamp_ns", "ego_translation_m", "centroid_m", "track_id", "label_probabilities", "tl_face_id"):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name


def test_density_makes_denser_scenes(net):
    sparse, dense = (generate_scenes(net, 5, [0], SceneParams(n_frames=60, density=d))[0] for d in (0.5, 2.0))
    assert dense.label_pass().sum() > 1.3 * sparse.label_pass().sum()
    nn = nearest_neighbour_m(dense, dense.label_pass())
    nn = nn[np.isfinite(nn)]
    assert np.mean(nn < 4.0) > 0.05  # the study's "dense" agents exist


def test_bad_arguments(tmp_path):
    for kw in ({"n_scenes": 0}, {"n_frames": 1}, {"density": 0.0}):
        with pytest.raises(ValueError):
            generate_dataset(tmp_path / "x", **kw)


def test_network_for_seed_is_the_dataset_map():
    assert network_for_seed(4).lane_ids == network_for_seed(4).lane_ids
    assert network_for_seed(4).lane_ids != network_for_seed(5).lane_ids
