"""Check once, with the l5kit 1.5.0 venv, that l5kit reads what lyftprep writes (store + semantic map).

Usage: $L5KIT_VENV/bin/python benchmarks/l5kit_reads_ours.py DATASET_DIR   (from `lyftprep synth --out DATASET_DIR`)
Opens a copy of DATASET_DIR/scenes.zarr with ChunkedDataset, builds a py_semantic rasteriser on
DATASET_DIR/semantic_map.pb + meta.json, and draws an EgoDataset and an AgentDataset sample.
"""

import os
import shutil
import sys
import tempfile

import numpy as np

np.int = int  # l5kit 1.5.0 still uses the aliases numpy >= 1.24 removed
np.bool = bool
np.float = float

from l5kit.data import ChunkedDataset, LocalDataManager  # noqa: E402
from l5kit.dataset import AgentDataset, EgoDataset  # noqa: E402
from l5kit.rasterization import build_rasterizer  # noqa: E402

src = sys.argv[1]
tmp = tempfile.mkdtemp()
shutil.copytree(os.path.join(src, "scenes.zarr"), os.path.join(tmp, "scenes.zarr"))  # l5kit writes a mask there
zd = ChunkedDataset(os.path.join(tmp, "scenes.zarr")).open()
print(zd)
cfg = {
    "model_params": {"history_num_frames": 10, "future_num_frames": 50, "step_time": 0.1, "render_ego_history": True},
    "raster_params": {
        "raster_size": [224, 224], "pixel_size": [0.5, 0.5], "ego_center": [0.5, 0.5], "map_type": "py_semantic",
        "satellite_map_key": "x", "semantic_map_key": "semantic_map.pb", "dataset_meta_key": "meta.json",
        "filter_agents_threshold": 0.5, "disable_traffic_light_faces": False, "set_origin_to_bottom": True,
    },
}
rast = build_rasterizer(cfg, LocalDataManager(src))
ego = EgoDataset(cfg, zd, rast)
s = ego[len(ego) // 2]
print("EgoDataset", len(ego), "image", s["image"].shape, "targets available", int(s["target_availabilities"].sum()))
agents = AgentDataset(cfg, zd, rast)
s = agents[len(agents) // 2]
print("AgentDataset", len(agents), "image", s["image"].shape, "track", int(s["track_id"]))
print("OK: l5kit reads lyftprep's store and map")
shutil.rmtree(tmp)
