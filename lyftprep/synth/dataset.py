"""``generate_dataset``: a synthetic Lyft-style dataset folder (``scenes.zarr``, ``semantic_map.pb``, ``meta.json``).

One road network per dataset (like the real dataset: one map, many scenes at different places and times on it),
drawn from ``SeedSequence(seed)``; scene k is drawn from ``SeedSequence(seed, spawn_key=(k,))``, so it is the
same whatever ``n_scenes`` is, and the whole folder is byte-identical for the same arguments.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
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


_WORKER: dict = {}


def _init_worker(seed: int, params: SceneParams) -> None:
    _WORKER["net"] = network_for_seed(seed)
    _WORKER["seed"], _WORKER["params"] = seed, params


def _worker_scene(k: int):
    return generate_scenes(_WORKER["net"], _WORKER["seed"], [k], _WORKER["params"])[0]


def default_workers(n_scenes: int) -> int:
    """Processes for ``n_scenes``: one per CPU (at most 8) for 4+ scenes, none inside a daemon process (a Dask
    or multiprocessing worker cannot start children)."""
    if n_scenes < 4 or multiprocessing.current_process().daemon:
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_scenes, 8))


def generate_dataset(
    out_dir: str | os.PathLike[str],
    n_scenes: int = 8,
    seed: int = 0,
    n_frames: int = 248,
    density: float = 1.0,
    params: SceneParams | None = None,
    workers: int | None = 1,
) -> dict[str, Path]:
    """Write a synthetic dataset into ``out_dir`` (its three files are replaced); returns their paths under the
    keys ``scenes``, ``map`` and ``meta``.

    ``workers`` processes simulate scenes in parallel (``None``: :func:`default_workers`); the output does not
    depend on it, since every scene has its own seed sequence. The default is 1 because worker processes are
    spawned, which re-imports the caller's main script: only ask for more from a guarded entry point (the CLI
    does)."""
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
    n_workers = default_workers(n_scenes) if workers is None else max(1, int(workers))
    if n_workers > 1:
        # spawn, not fork: the caller may have threads (Dask, zarr codecs) that fork would copy mid-flight
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            n_workers, mp_context=ctx, initializer=_init_worker, initargs=(seed, scene_params)
        ) as ex:
            scenes = list(ex.map(_worker_scene, range(n_scenes)))
    else:
        scenes = generate_scenes(net, seed, range(n_scenes), scene_params)
    paths = {"scenes": out / SCENES_NAME, "map": out / MAP_NAME, "meta": out / META_NAME}
    write_store(paths["scenes"], scenes_to_arrays(scenes), overwrite=True)
    write_semantic_map(paths["map"], vmap, name=f"lyftprep-synth-{seed}")
    meta = {"world_to_ecef": np.asarray(vmap.world_to_ecef).tolist(), "generator": "lyftprep.synth", "seed": seed}
    tmp = paths["meta"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, paths["meta"])
    return paths
