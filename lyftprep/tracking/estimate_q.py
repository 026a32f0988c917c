"""Re-estimate the tracker's process noise Q for Lyft at 10 Hz from dataset tracks (the ``lyft-10hz`` preset).

The published Q is the variance of frame-to-frame second differences of ground-truth positions and yaw at
nuScenes' 2 Hz keyframes. Here the same statistic is taken at Lyft's 10 Hz, per tracker class, over every
triple of consecutive frames (f-1, f, f+1) of one dataset track whose three rows are detections of the same
class. Yaw differences are taken modulo π (folded into [-π/2, π/2)), because the tracker treats a heading flip
as no error; without the fold a few flipped pedestrian boxes would dominate the yaw variance.

This reads dataset ``track_id`` on purpose: Q describes how ground-truth objects move. The tracker itself only
uses the resulting constants (``lyftprep.tracking.presets.LYFT_10HZ_Q``). Run
``python -m lyftprep.tracking.estimate_q STORE [STORE ...]`` to print them for other data.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable

import numpy as np

from lyftprep.scene import Scene
from lyftprep.tracking.classes import TRACKER_CLASSES, tracker_class


def fold_half_turn(angle_rad: np.ndarray) -> np.ndarray:
    """Angles modulo π, in [-π/2, π/2)."""
    return (angle_rad + np.pi / 2) % np.pi - np.pi / 2


def second_differences(scene: Scene, label_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) second differences of (x_m, y_m, yaw_rad), (K,) class index) over the scene's valid triples."""
    cls = tracker_class(scene.label_probabilities, label_threshold)
    frame = scene.agent_frame
    order = np.lexsort((frame, scene.track_id))
    t, f, c = scene.track_id[order], frame[order], cls[order]
    xy = np.asarray(scene.centroid_m, dtype=np.float64)[order]
    yaw = np.asarray(scene.yaw_rad, dtype=np.float64)[order]
    if t.shape[0] < 3:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int8)
    same = (t[2:] == t[:-2]) & (f[2:] - f[:-2] == 2)  # rows sorted by (track, frame): then the middle matches
    same &= (c[:-2] >= 0) & (c[:-2] == c[1:-1]) & (c[1:-1] == c[2:])
    d2_xy = xy[2:] - 2.0 * xy[1:-1] + xy[:-2]
    d1_yaw = fold_half_turn(np.diff(yaw))
    d2_yaw = fold_half_turn(d1_yaw[1:] - d1_yaw[:-1])
    d2 = np.concatenate([d2_xy, d2_yaw[:, None]], axis=1)
    return d2[same], c[1:-1][same]


def estimate_q(scenes: Iterable[Scene], label_threshold: float = 0.5) -> dict[str, tuple[float, float, float, int]]:
    """Per tracker class: (var x, var y, var yaw, number of triples); classes without triples are left out.

    Units: m² and rad² per frame⁴ at the data's own frame rate (per-frame units, like the tracker's state).
    """
    parts = [second_differences(s, label_threshold) for s in scenes]
    d2 = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3))
    c = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, dtype=np.int8)
    out = {}
    for i, name in enumerate(TRACKER_CLASSES):
        sel = d2[c == i]
        if sel.shape[0]:
            v = np.var(sel, axis=0)
            out[name] = (float(v[0]), float(v[1]), float(v[2]), int(sel.shape[0]))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+", help="l5kit-format zarr stores")
    parser.add_argument("--label-threshold", type=float, default=0.5)
    args = parser.parse_args(argv)
    from lyftprep.io import open_store

    scenes = []
    for path in args.stores:
        store = open_store(path)
        scenes.extend(store.read_scene(i) for i in range(store.n_scenes))
    for name, (vx, vy, vyaw, n) in estimate_q(scenes, args.label_threshold).items():
        print(f"{name:<11} q_x={vx!r} q_y={vy!r} q_yaw={vyaw!r} triples={n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
