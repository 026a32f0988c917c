#!/usr/bin/env python
"""Regenerate ``tests/maps/data/unseen_*``: a map the raster code was not tuned on, and l5kit's images of it.

Run from the repo root with lyftprep's python; it calls the l5kit venv (``/root/l5kit-venv``) once:

    .venv/bin/python tests/maps/make_unseen_reference.py

Writes ``unseen_map.pb`` (a small city from :func:`lyftprep.maps.dense.generate_dense_map` with another seed,
rotation and lane count than the benchmark's), ``unseen_meta.json``, and ``unseen_l5kit.npz`` (per frame: ego
pose, ACTIVE face ids, ``raster_from_world``, and l5kit 1.5.0's ``render_semantic_map`` uint8 RGB image).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from lyftprep.maps.dense import generate_dense_map, light_cycle_faces
from lyftprep.maps.writer import write_semantic_map

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
L5KIT_PY = Path("/root/l5kit-venv/bin/python")
W2E = [
    [0.846617444, 0.323463078, -0.422623402, -2698767.44],
    [-0.532201938, 0.514559352, -0.672301845, -4293151.58],
    [-3.05311332e-16, 0.794103464, 0.6077826, 3855164.76],
    [0.0, 0.0, 0.0, 1.0],
]
FRAMES = (40, 95, 170, 260, 345, 430)


def main() -> int:
    out = HERE / "data"
    out.mkdir(exist_ok=True)
    dense = generate_dense_map(
        np.array(W2E),
        n_elements=900,
        seed=7,
        block_m=95.0,
        n_lanes_per_dir=2,
        n_segments=3,
        origin_xy_m=(-600.0, 1200.0),
        rotation_rad=1.1,
    )
    write_semantic_map(out / "unseen_map.pb", dense.vmap)
    (out / "unseen_meta.json").write_text(json.dumps({"world_to_ecef": W2E}))
    idx = np.array(FRAMES)
    xy, yaw = dense.route_xy_m[idx], dense.route_yaw_rad[idx]
    faces = light_cycle_faces(dense, xy, period_frames=7, seed=3)  # lights change between the sampled frames
    k = max(len(f) for f in faces)
    active = np.full((len(idx), k), "", dtype="<U16")
    for i, f in enumerate(faces):
        active[i, : len(f)] = f
    trans = np.concatenate([xy, np.zeros((len(idx), 1))], axis=1)
    rot = np.zeros((len(idx), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = (
        np.cos(yaw),
        -np.sin(yaw),
        np.sin(yaw),
        np.cos(yaw),
        1.0,
    )
    with tempfile.TemporaryDirectory() as tmp:
        frames = Path(tmp) / "frames.npz"
        np.savez(frames, ego_translation=trans, ego_rotation=rot, active_face_ids=active)
        images = Path(tmp) / "images.npz"
        subprocess.run(
            [
                str(L5KIT_PY),
                str(REPO / "benchmarks" / "l5kit_semantic.py"),
                "--map",
                str(out / "unseen_map.pb"),
                "--meta",
                str(out / "unseen_meta.json"),
                "--frames",
                str(frames),
                "--no-timing",
                "--save-images",
                str(images),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        img = np.load(images)["image"]
    c, s = np.cos(yaw), np.sin(yaw)
    rfw = []
    for i in range(len(idx)):
        world_from_bev = np.array([[c[i], -s[i], xy[i, 0]], [s[i], c[i], xy[i, 1]], [0, 0, 1.0]])
        rfw.append(np.array([[4.0, 0, 256], [0, -4.0, 256], [0, 0, 1]]) @ np.linalg.inv(world_from_bev))
    np.savez_compressed(
        out / "unseen_l5kit.npz",
        route_index=idx,
        ego_translation=trans,
        ego_rotation=rot,
        active_face_ids=active,
        raster_from_world=np.array(rfw),
        semantic_image_u8=img,
    )
    print({p.name: p.stat().st_size for p in sorted(out.glob("unseen_*"))})
    return 0


if __name__ == "__main__":
    sys.exit(main())
