#!/usr/bin/env python
"""Write l5kit 1.5.0 golden arrays for lyftprep's correctness tests.

Run with the l5kit reference venv's python (see ``benchmarks/l5kit_venv.sh``), never with lyftprep's venv:

    "${L5KIT_VENV:-$HOME/.cache/lyftprep/l5kit-venv}/bin/python" tests/golden/make_l5kit_golden.py \
        ../shared/data/lyft-sample tests/golden

The first argument is the sample folder holding ``single_scene.zarr`` (or a ``.zarr`` store itself). The store
is copied to a temporary folder first, because l5kit writes ``agents_mask/<threshold>`` into the dataset
folder. This script only imports and calls l5kit; it contains no l5kit code. See ``tests/golden/README.md``.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

# l5kit 1.5.0 still uses the aliases numpy >= 1.24 removed; restore them before importing l5kit.
np.int = int  # type: ignore[attr-defined]
np.bool = bool  # type: ignore[attr-defined]
np.float = float  # type: ignore[attr-defined]

import zarr  # noqa: E402  (zarr 2.x inside the l5kit venv)
import l5kit  # noqa: E402
from l5kit.data import ChunkedDataset, LocalDataManager  # noqa: E402
from l5kit.dataset import AgentDataset, EgoDataset  # noqa: E402
from l5kit.rasterization import build_rasterizer  # noqa: E402

THRESHOLD = 0.5
HISTORY = 10
FUTURE = 50
P = HISTORY + 1

CFG = {
    "format_version": 4,
    "model_params": {
        "history_num_frames": HISTORY,
        "future_num_frames": FUTURE,
        "step_time": 0.1,
        "render_ego_history": True,
    },
    "raster_params": {
        "raster_size": [512, 512],
        "pixel_size": [0.25, 0.25],
        "ego_center": [0.5, 0.5],
        "map_type": "box_debug",
        "satellite_map_key": "aerial_map.png",
        "semantic_map_key": "semantic_map.pb",
        "dataset_meta_key": "meta.json",
        "filter_agents_threshold": THRESHOLD,
        "disable_traffic_light_faces": False,
        "set_origin_to_bottom": True,
    },
}

RAW_FRAMES = (0, 13, 130)
RAW_LIMIT_BYTES = 300_000
TOTAL_LIMIT_BYTES = 1_500_000  # budget of the three .npz files; history_world/target_world are dropped above it


def versions() -> dict:
    import cv2
    import torch

    return {
        "l5kit": getattr(l5kit, "__version__", "1.5.0"),
        "numpy": np.__version__,
        "zarr": zarr.__version__,
        "opencv": cv2.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "numpy_shims": "np.int = int, np.bool = bool, np.float = float",
    }


def copy_store(src: Path, dst_root: Path) -> Path:
    """Copy a zarr directory store into dst_root and make the copy writable (the source may be read-only)."""
    dst = dst_root / src.name
    shutil.copytree(src, dst, copy_function=shutil.copyfile)
    for dirpath, dirnames, filenames in os.walk(dst):
        os.chmod(dirpath, 0o755)
        for f in filenames:
            os.chmod(os.path.join(dirpath, f), 0o644)
    mask_dir = dst / "agents_mask"
    if mask_dir.exists():  # force l5kit to compute the mask itself
        shutil.rmtree(mask_dir)
    return dst


def npz_nbytes(**arrays) -> int:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getbuffer().nbytes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sample", type=Path, help="lyft-sample folder (with single_scene.zarr) or a .zarr store")
    ap.add_argument("out", type=Path, help="output folder (tests/golden)")
    args = ap.parse_args()

    src = args.sample
    if not src.name.endswith(".zarr"):
        src = src / "single_scene.zarr"
    if not (src / ".zgroup").exists():
        print(f"error: {src} is not a zarr group", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"versions": versions(), "config": CFG, "source": str(src.resolve())}
    obs: dict = {}

    with tempfile.TemporaryDirectory(prefix="l5kit-golden-") as tmp:
        tmp = Path(tmp)
        store = copy_store(src, tmp)
        dm = LocalDataManager(str(tmp))
        ds = ChunkedDataset(str(store)).open()
        rast = build_rasterizer(CFG, dm)

        # ---- a. agents mask (computed and written by l5kit into the temp copy) ----
        # l5kit prints its report (to stderr here) and puts a zarr ProcessSynchronizer folder in gettempdir()
        old_tempdir, tempfile.tempdir = tempfile.tempdir, str(tmp)
        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(sys.stderr):
                warnings.simplefilter("ignore", RuntimeWarning)
                agent_ds = AgentDataset(CFG, ds, rast)
        finally:
            tempfile.tempdir = old_tempdir
        mask = np.asarray(zarr.load(str(store / f"agents_mask/{THRESHOLD}")))
        assert mask.dtype == np.uint32 and mask.shape == (len(ds.agents), 2), (mask.dtype, mask.shape)
        np.savez_compressed(args.out / "l5kit_agents_mask.npz", agents_mask=mask,
                            threshold=np.float64(THRESHOLD), meta_json=np.array(json.dumps(meta)))
        passing = (mask[:, 0] >= 10) & (mask[:, 1] >= 1)
        obs["agents_rows"] = int(len(mask))
        obs["mask_nonzero_rows"] = int((mask.sum(1) > 0).sum())
        obs["agent_dataset_len"] = int(len(agent_ds))
        obs["mask_passing_rows"] = int(passing.sum())
        assert np.array_equal(np.nonzero(passing)[0], agent_ds.agents_indices)

        # ---- b. every AgentDataset sample ----
        n = len(agent_ds)
        cols: dict[str, list] = {k: [] for k in (
            "agent_row", "scene_index", "frame_index", "timestamp", "track_id", "centroid", "yaw", "extent",
            "world_from_agent", "history_positions", "history_yaws", "history_availabilities", "history_extents",
            "target_positions", "target_yaws", "target_availabilities", "target_extents")}
        agents_track = ds.agents["track_id"][:]
        for i in range(n):
            s = agent_ds[i]
            row = int(agent_ds.agents_indices[i])
            assert int(agents_track[row]) == int(s["track_id"])
            cols["agent_row"].append(row)
            cols["scene_index"].append(s["scene_index"])
            cols["frame_index"].append(s["frame_index"])
            cols["timestamp"].append(s["timestamp"])
            cols["track_id"].append(s["track_id"])
            cols["centroid"].append(s["centroid"])
            cols["yaw"].append(s["yaw"])
            cols["extent"].append(s["extent"])
            cols["world_from_agent"].append(s["world_from_agent"])
            for k in ("history_positions", "history_yaws", "history_availabilities", "history_extents",
                      "target_positions", "target_yaws", "target_availabilities"):
                cols[k].append(s[k])
            cols["target_extents"].append(s["future_extents"])  # l5kit's name is future_extents
        dtypes = {"agent_row": np.int64, "scene_index": np.int64, "frame_index": np.int64, "timestamp": np.int64,
                  "track_id": np.int64, "centroid": np.float64, "yaw": np.float32, "extent": np.float32,
                  "world_from_agent": np.float64}
        samples = {}
        for k, v in cols.items():
            a = np.asarray(v)
            if k in dtypes:
                a = a.astype(dtypes[k])
            else:
                assert a.dtype == np.float32, (k, a.dtype)
            samples[k] = a
        # yaw is a Python float made from the agent's float32 yaw, so float32 holds it exactly
        assert np.array_equal(samples["yaw"].astype(np.float64), np.asarray(cols["yaw"], dtype=np.float64))

        def to_world(pos, avail, wfa):
            p = pos.astype(np.float64)
            w = np.einsum("nij,ntj->nti", wfa[:, :2, :2], p) + wfa[:, None, :2, 2]
            return w * (avail[..., None] > 0)

        world = {
            "history_world": to_world(samples["history_positions"], samples["history_availabilities"],
                                      samples["world_from_agent"]),
            "target_world": to_world(samples["target_positions"], samples["target_availabilities"],
                                     samples["world_from_agent"]),
        }

        ha, ta = samples["history_availabilities"], samples["target_availabilities"]

        def holes(av):
            # a 0 step that has a 1 step further from the present
            cnt = 0
            for r in av:
                nz = np.nonzero(r)[0]
                if len(nz) and (r[: nz.max() + 1] == 0).any():
                    cnt += 1
            return cnt

        obs["history_avail_holes"] = holes(ha)
        obs["target_avail_holes"] = holes(ta)
        obs["history_full"] = int((ha.sum(1) == P).sum())
        obs["target_full"] = int((ta.sum(1) == FUTURE).sum())
        obs["target_avail_hist"] = np.bincount(ta.sum(1).astype(int), minlength=FUTURE + 1).tolist()
        for k in ("history_positions", "target_positions", "history_yaws", "target_yaws", "history_extents",
                  "target_extents"):
            a = samples[k]
            obs[f"neg_zero_{k}"] = int((np.signbit(a) & (a == 0)).sum())
        obs["present_pos_abs_max"] = float(np.abs(samples["history_positions"][:, 0]).max())
        obs["present_yaw_abs_max"] = float(np.abs(samples["history_yaws"][:, 0]).max())
        obs["frame_index_range"] = [int(samples["frame_index"].min()), int(samples["frame_index"].max())]

        # ---- c. EgoDataset occupancy (box_debug) ----
        ego_ds = EgoDataset(CFG, ds, rast)
        obs["ego_dataset_len"] = len(ego_ds)
        frames = np.unique(np.round(np.linspace(0, len(ego_ds) - 1, 20)).astype(np.int64))
        occ, rfw, cen, yaw, raw, nonbin = [], [], [], [], {}, 0
        thr = np.float32(128 / 255 - 1e-6)
        for f in frames:
            s = ego_ds[int(f)]
            img = s["image"]
            assert img.shape == (2 * P, 512, 512) and img.dtype == np.float32
            u8 = np.round(img * 255).astype(np.uint8)
            assert np.array_equal(u8.astype(np.float32) / 255, img)
            nonbin += int(((u8 > 0) & (u8 < 255)).sum())
            union = (img[:P] >= thr) | (img[P:] >= thr)
            occ.append(np.packbits(union, axis=-1))
            rfw.append(s["raster_from_world"])
            cen.append(s["centroid"])
            yaw.append(s["yaw"])
            if int(f) in RAW_FRAMES:
                raw[int(f)] = u8
                obs[f"frame{int(f)}_nonempty_channels"] = [int(c) for c in np.nonzero(u8.reshape(2 * P, -1).max(1))[0]]
        ego = {
            "frame_index": frames,
            "occupancy_bits": np.stack(occ),
            "raster_from_world": np.asarray(rfw, dtype=np.float64),
            "ego_centroid": np.asarray(cen, dtype=np.float64),
            "ego_yaw": np.asarray(yaw, dtype=np.float64),
            "threshold": np.float64(128 / 255),
            "meta_json": np.array(json.dumps(meta)),
        }
        obs["occupancy_bits_shape"] = list(ego["occupancy_bits"].shape)
        obs["ego_antialiased_pixels_20_frames"] = nonbin
        raw_arr = np.stack([raw[f] for f in RAW_FRAMES])
        raw_size = npz_nbytes(raw_u8_frames=raw_arr)
        obs["raw_u8_frames_npz_bytes"] = raw_size
        if raw_size < RAW_LIMIT_BYTES:
            ego["raw_u8_frames"] = raw_arr
            ego["raw_frame_index"] = np.asarray(RAW_FRAMES, dtype=np.int64)
        np.savez_compressed(args.out / "l5kit_ego_occupancy.npz", **ego)
        obs["ego_has_raw"] = raw_size < RAW_LIMIT_BYTES

        # agent samples last: history_world/target_world only if all three files stay within the budget
        base = dict(samples, meta_json=np.array(json.dumps(meta)))
        with_world = dict(base, **world)
        size_world = npz_nbytes(**with_world)
        obs["agent_samples_npz_bytes_with_world"] = size_world
        others = sum((args.out / f).stat().st_size for f in ("l5kit_agents_mask.npz", "l5kit_ego_occupancy.npz"))
        keep_world = size_world + others <= TOTAL_LIMIT_BYTES
        np.savez_compressed(args.out / "l5kit_agent_samples.npz", **(with_world if keep_world else base))
        obs["agent_samples_has_world"] = bool(keep_world)

        # cross-check against the shared map reference (same frames, same matrices), when present
        ref = Path(args.sample) / "maps" / "map_a_l5kit_reference.npz"
        if ref.exists():
            r = np.load(ref)
            obs["matches_map_reference_frames"] = bool(np.array_equal(r["frame_index"], frames))
            obs["map_reference_raster_from_world_max_abs_diff"] = float(
                np.abs(r["raster_from_world"] - ego["raster_from_world"]).max())
            obs["matches_map_reference_centroid_yaw"] = bool(
                np.array_equal(r["ego_centroid"], ego["ego_centroid"]) and np.array_equal(r["ego_yaw"], ego["ego_yaw"]))

    for f in ("l5kit_agents_mask.npz", "l5kit_agent_samples.npz", "l5kit_ego_occupancy.npz"):
        obs[f"bytes_{f}"] = (args.out / f).stat().st_size
    print(json.dumps({"meta": meta, "observed": obs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
