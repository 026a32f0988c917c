"""Small hand-made scenes on which the height residual of the published 7-D distance decides the tracks.

Shared by ``tests/golden/make_published_tracks.py`` (which runs the published tracker on them and saves its
output) and ``tests/tracking/test_published.py`` (which pins lyftprep's ``nuscenes-verbatim`` to that output).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lyftprep.scene import Scene
from tests.tracking.conftest import scene_from_rows


def height_case() -> Scene:
    """Two stationary cars, far apart, 12 frames.

    - Gate: car 1 at (0, 0) is 1.5 m tall for 8 frames, then its detection reports 3.6 m. The 2.1 m height jump
      alone is about 13 standard deviations of the height innovation, so the published distance rejects the pair
      (gate 11) and a new track starts; a distance without h keeps the track.
    - Greedy: car 2 sits at (100, 0), 1.5 m tall. From frame 8 on a second car (3) appears 0.25 m from it along x
      with a height of 2.6 m while car 2's own detection moves 0.3 m along y. By position alone the new car's box
      is the nearer one and takes car 2's track; with h, car 2's own detection (same height) wins.
    """
    rows = []
    for f in range(12):
        rows.append((f, 1, 0.0, 0.0, 1.5 if f < 8 else 3.6))
        rows.append((f, 2, 100.0, 0.0 if f < 8 else 0.3, 1.5))
        if f >= 8:
            rows.append((f, 3, 100.25, 0.0, 2.6))
    frame, tid, x, y, h = map(np.array, zip(*rows))
    scene = scene_from_rows(frame, tid, np.stack([x, y], 1), "CAR")
    order = np.argsort(frame, kind="stable")
    extent = scene.extent_m.copy()
    extent[:, 2] = h[order]
    return dataclasses.replace(scene, extent_m=extent, _cache={})


CASES = {"height_case": height_case}
