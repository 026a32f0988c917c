"""Run the *published* StanfordIPRL-TRI tracker on the real sample scene and save its tracks per detection row.

The published code (eddyhkchiu/mahalanobis_3d_multi_object_tracking, ``main.py``) is licensed for research use
only and may not be copied into lyftprep, so this script does not contain it: it imports the reader's own
checkout of that repository and drives its ``AB3DMOT`` class with the real scene's boxes, in the configuration
of its ``run.sh`` (``main.py val 2 m 11 greedy true nuscenes``: covariance 2, Mahalanobis distance, gate 11,
greedy matching, angular velocity). ``tests/tracking/test_published.py`` compares lyftprep's
``tracker-nuscenes-verbatim`` with the saved file, so CI needs neither the published code nor its dependencies.

    REPO=$(mktemp -d) && git --git-dir=<bare clone of eddyhkchiu/mahalanobis_3d_multi_object_tracking> \\
        archive 293388853c70ab04b80a1d75bb69c5cd0e657f9b | tar -x -C "$REPO"
    # step 1, lyftprep's venv: the boxes of the real scene and of tests/tracking/published_cases.py
    .venv/bin/python tests/golden/make_published_tracks.py boxes \\
        ../shared/data/lyft-sample/single_scene.zarr /tmp/boxes.npz
    # step 2, any Python with numpy and filterpy (no lyftprep needed); run with numpy 1.26.4 and 2.4.6: identical
    .venv/bin/python tests/golden/make_published_tracks.py run "$REPO" /tmp/boxes.npz tests/golden/published_tracks.npz

What the driver supplies (the rest is the published code; one line adapted as it is loaded, see
``_NUMPY_COMPAT``):
- The nuScenes-specific reading of ``track_nuscenes`` is replaced by the real scene: frame by frame, every row
  that passes the label filter and has a tracked class (``lyftprep.tracking.classes.tracker_class``, TRACKING.md
  §2's class map) becomes a detection ``[h, w, l, x, y, z, yaw]`` = ``[extent h, extent w, extent l, centroid x,
  centroid y, 0, yaw]`` in the published input order, with ``info = [row, 1.0]`` (row index, detection score).
- As ``track_nuscenes`` does: one ``AB3DMOT(2, tracking_name=c, use_angular_velocity=True,
  tracking_nuscenes=True)`` per class of ``NUSCENES_TRACKING_NAMES``, created per scene, and ``update`` called
  in that class order only for classes with at least one detection in the frame. ``update`` reads the module
  global ``use_angular_velocity`` (set by ``main.py``'s ``__main__`` block), so the driver sets it to True.
  ``KalmanBoxTracker.count`` is reset per scene (lyftprep restarts its IDs per scene; IDs are compared up to
  relabelling anyway).
- Per detection row it records the ID (``trk.id + 1``, as the published output writes it) of the tracker whose
  ``info`` holds that row after the frame's update (matched or born in that frame), whether the row is in the
  frame's returned (reported) tracks, and the tracker's 11-D filtered state ``[x, y, z, yaw, l, w, h, vx, vy, vz,
  yaw_rate]``.
- Imports the published module needs but this use never reaches are stubbed: ``numba.jit`` (identity; it only
  decorates the IoU helpers), ``sklearn.utils.linear_assignment_`` (the Hungarian variant), ``nuscenes``,
  ``pyquaternion``, ``tqdm``, ``glob2``. ``filterpy`` is the real one (the test extra's pin).

``--equal-heights H`` replaces every height by H (the case in which the 5-D distance that ignored h agreed with
the published code exactly).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import types
from pathlib import Path

import numpy as np


def _stub_modules() -> None:
    def module(name: str, **attrs) -> None:
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        sys.modules[name] = m

    def unreachable(*_a, **_k):
        raise RuntimeError("stubbed: not used by the run.sh configuration")

    module("numba", jit=lambda f=None, **_k: f if f is not None else (lambda g: g))
    module("sklearn")
    module("sklearn.utils")
    module("sklearn.utils.linear_assignment_", linear_assignment=unreachable)
    module("nuscenes", NuScenes=unreachable)
    module("nuscenes.eval")
    module("nuscenes.eval.common")
    module("nuscenes.eval.common.data_classes", EvalBoxes=unreachable)
    module("nuscenes.eval.tracking")
    module("nuscenes.eval.tracking.data_classes", TrackingBox=unreachable)
    module("nuscenes.eval.detection")
    module("nuscenes.eval.detection.data_classes", DetectionBox=unreachable)
    module("pyquaternion", Quaternion=unreachable)
    module("tqdm", tqdm=unreachable)
    module("glob2")


# numpy >= 1.24 refuses to store a list of (1,)-shaped arrays into a row (main.py:542); the same values, as the
# old numpy stored them. The only change made to the published code, applied to the loaded text, not to the file.
_NUMPY_COMPAT = (
    (
        "trk[:] = [pos[0], pos[1], pos[2], pos[3], pos[4], pos[5], pos[6]]",
        "trk[:] = pos[:7, 0]",
    ),
)


def _load_published(published_dir: Path) -> types.ModuleType:
    path = published_dir / "main.py"
    source = path.read_text()
    for old, new in _NUMPY_COMPAT:
        if source.count(old) != 1:
            raise SystemExit(f"{path}: expected the line {old!r} once; is this the published main.py?")
        source = source.replace(old, new)
    main = types.ModuleType("main")
    main.__file__ = str(path)
    sys.modules["main"] = main
    sys.path.insert(0, str(published_dir))  # its own covariance.py, utils.py
    try:
        exec(compile(source, str(path), "exec"), main.__dict__)
    finally:
        sys.path.remove(str(published_dir))
    return main


def _boxes(scene, label_threshold: float) -> dict[str, np.ndarray]:
    from lyftprep.tracking.classes import tracker_class

    return {
        "agent_offsets": scene.agent_offsets,
        "centroid_m": scene.centroid_m,
        "extent_m": scene.extent_m,
        "yaw_rad": scene.yaw_rad,
        "tracker_class": tracker_class(scene.label_probabilities, label_threshold),
    }


def export_boxes(store: Path, out: Path, label_threshold: float = 0.5) -> None:
    """Step 1 (lyftprep's environment): the detections of the real scene (``real``) and of the hand-made cases
    of ``tests/tracking/published_cases.py`` as plain arrays ``<case>.<field>`` for step 2."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from lyftprep.io import open_store
    from tests.tracking.published_cases import CASES

    scenes = {"real": open_store(store).read_scene(0), **{name: make() for name, make in CASES.items()}}
    arrays = {f"{case}.{k}": v for case, scene in scenes.items() for k, v in _boxes(scene, label_threshold).items()}
    np.savez_compressed(out, **arrays)


def run_published(published_dir: Path, boxes: dict, class_names: tuple[str, ...], equal_height: float | None = None):
    """Step 2 (numpy < 2, filterpy): the published tracker over one scene's boxes.

    Returns (track_id, confirmed, state) per agent row; ``track_id`` is 0 for rows that are not tracked
    detections, ``state`` NaN there.
    """
    _stub_modules()
    main = _load_published(published_dir)
    main.use_angular_velocity = True  # the run.sh value; update() reads this module global

    offsets, centroid, extent = boxes["agent_offsets"], boxes["centroid_m"], boxes["extent_m"]
    yaw, cls = boxes["yaw_rad"], boxes["tracker_class"]
    n = cls.shape[0]
    track_id = np.zeros(n, dtype=np.int64)
    confirmed = np.zeros(n, dtype=bool)
    state = np.full((n, 11), np.nan)
    main.KalmanBoxTracker.count = 0
    trackers = {
        name: main.AB3DMOT(2, tracking_name=name, use_angular_velocity=True, tracking_nuscenes=True)
        for name in main.NUSCENES_TRACKING_NAMES
    }
    height = extent[:, 2] if equal_height is None else np.full(n, equal_height, dtype=np.float32)
    for f in range(offsets.shape[0] - 1):
        lo, hi = int(offsets[f]), int(offsets[f + 1])
        for name in main.NUSCENES_TRACKING_NAMES:
            if name not in class_names:
                continue  # trailer: no Lyft label maps to it, so it never has a detection
            rows = np.flatnonzero(cls[lo:hi] == class_names.index(name)) + lo
            if rows.shape[0] == 0:
                continue
            ext = extent[rows].astype(np.float64)
            dets = np.stack(
                [
                    height[rows].astype(np.float64),
                    ext[:, 1],
                    ext[:, 0],
                    centroid[rows, 0],
                    centroid[rows, 1],
                    np.zeros(rows.shape[0]),
                    yaw[rows].astype(np.float64),
                ],
                axis=1,
            )
            info = np.stack([rows.astype(np.float64), np.ones(rows.shape[0])], axis=1)
            mot = trackers[name]
            ret = mot.update({"dets": dets, "info": info}, "m", 11.0, "greedy", "scene")
            for trk in mot.trackers:
                if trk.time_since_update == 0:
                    row = int(trk.info[0])
                    track_id[row] = trk.id + 1
                    state[row] = np.asarray(trk.kf.x, dtype=np.float64).reshape(-1)
            in_frame = set(rows.tolist())
            for r in ret:  # [h, w, l, x, y, z, yaw, id, row, score]: reported tracks, stale info for coasting ones
                row = int(r[8])
                if row in in_frame and track_id[row] == int(r[7]):
                    confirmed[row] = True
    return track_id, confirmed, state


# The tracker classes in lyftprep's index order (lyftprep.tracking.classes.TRACKER_CLASSES; step 2 runs without
# lyftprep, the test checks the two agree).
CLASS_NAMES = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "truck")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    b = sub.add_parser("boxes", help="step 1, in lyftprep's venv: the real scene's detections to an .npz")
    b.add_argument("store", type=Path, help="the real sample zarr")
    b.add_argument("out", type=Path)
    r = sub.add_parser("run", help="step 2, with numpy < 2 and filterpy: the published tracker on those boxes")
    r.add_argument("published_dir", type=Path, help="a checkout of eddyhkchiu/mahalanobis_3d_multi_object_tracking")
    r.add_argument("boxes", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("--equal-heights", type=float, default=None)
    args = ap.parse_args()
    if args.step == "boxes":
        export_boxes(args.store, args.out)
        return

    with np.load(args.boxes) as z:
        arrays = {k: z[k] for k in z.files}
    out = {}
    for case in sorted({k.split(".")[0] for k in arrays}):
        boxes = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(case + ".")}
        track_id, confirmed, state = run_published(args.published_dir, boxes, CLASS_NAMES, args.equal_heights)
        out.update({f"{case}.track_id": track_id, f"{case}.confirmed": confirmed, f"{case}.state": state})
        tracked = track_id > 0
        print(
            f"{case}: {int(tracked.sum())} detection rows, {np.unique(track_id[tracked]).shape[0]} tracks, "
            f"{int(confirmed.sum())} confirmed rows"
        )
    import filterpy

    meta = {
        "published": "eddyhkchiu/mahalanobis_3d_multi_object_tracking main.py (run.sh: val 2 m 11 greedy true)",
        "published_commit": "293388853c70ab04b80a1d75bb69c5cd0e657f9b",
        "cases": {"real": "../shared/data/lyft-sample/single_scene.zarr scene 0", "height_case": "published_cases"},
        "label_threshold": 0.5,
        "equal_heights": args.equal_heights,
        "filterpy": filterpy.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **out, meta_json=np.array(json.dumps(meta)))


if __name__ == "__main__":
    main()
