"""``generate_dataset``: a synthetic Lyft-style dataset folder (``scenes.zarr``, ``semantic_map.pb``, ``meta.json``).

One road network per dataset (like the real dataset: one map, many scenes at different places and times on it),
drawn from ``SeedSequence(seed)``; scene k is drawn from ``SeedSequence(seed, spawn_key=(k,))``, so it is the
same whatever ``n_scenes`` is, and the whole folder is byte-identical for the same arguments.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from lyftprep.io.writer import scenes_to_arrays, write_store
from lyftprep.maps.writer import write_semantic_map
from lyftprep.synth.mapping import to_vector_map
from lyftprep.synth.roads import RoadNetwork, RoadParams, build_network
from lyftprep.synth.world import SceneParams, simulate_scene

SCENES_NAME = "scenes.zarr"
MAP_NAME = "semantic_map.pb"
META_NAME = "meta.json"


def network_for_seed(seed: int, params: RoadParams | None = None) -> RoadNetwork:
    """The road network of every dataset generated with ``seed``."""
    return build_network(np.random.default_rng(np.random.SeedSequence(seed)), params)


def generate_scenes(
    net: RoadNetwork, seed: int, scene_indices: range | list[int], params: SceneParams | None = None
) -> list:
    """Scenes ``scene_indices`` of the dataset of ``seed`` on ``net`` (each from its own seed sequence)."""
    return [
        simulate_scene(net, np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,))), k, params)
        for k in scene_indices
    ]


def generate_dataset(
    out_dir: str | os.PathLike[str],
    n_scenes: int = 8,
    seed: int = 0,
    n_frames: int = 248,
    density: float = 1.0,
    params: SceneParams | None = None,
) -> dict[str, Path]:
    """Write a synthetic dataset into ``out_dir`` (its three files are replaced); returns their paths under the
    keys ``scenes``, ``map`` and ``meta``."""
    if n_scenes < 1:
        raise ValueError(f"n_scenes must be >= 1 (got {n_scenes})")
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2 (got {n_frames})")
    if not density > 0:
        raise ValueError(f"density must be > 0 (got {density})")
    base = params or SceneParams()
    scene_params = SceneParams(**{**base.__dict__, "n_frames": int(n_frames), "density": float(density)})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    map_rng = np.random.default_rng(np.random.SeedSequence(seed))
    net = build_network(map_rng)
    vmap = to_vector_map(net, map_rng)
    scenes = generate_scenes(net, seed, range(n_scenes), scene_params)
    paths = {"scenes": out / SCENES_NAME, "map": out / MAP_NAME, "meta": out / META_NAME}
    write_store(paths["scenes"], scenes_to_arrays(scenes), overwrite=True)
    write_semantic_map(paths["map"], vmap, name=f"lyftprep-synth-{seed}")
    meta = {"world_to_ecef": np.asarray(vmap.world_to_ecef).tolist(), "generator": "lyftprep.synth", "seed": seed}
    tmp = paths["meta"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, paths["meta"])
    return paths
