"""User-defined detection-noise families for the tests (``hook(tests.tracking.noise_hooks:<name>)``)."""

from __future__ import annotations

import numpy as np

from lyftprep.tracking.perception import Detections, noise_hook


@noise_hook(version=2)
def shift_east(det: Detections, rng: np.random.Generator, metres: float = 1.0) -> Detections:
    """Every box moved ``metres`` east, plus a tiny seeded wobble; identities kept."""
    xy = det.scene.centroid_m.copy()
    xy[:, 0] += metres + 1e-3 * rng.standard_normal(xy.shape[0])
    return det.with_rows(centroid_m=xy)


@noise_hook(version="1")
def every_other_frame(det: Detections, rng: np.random.Generator) -> Detections:
    """Drops the odd frames' detections and gives each remaining row its own identity."""
    keep = np.flatnonzero(det.scene.agent_frame % 2 == 0)
    out = det.take(keep)
    return out.with_rows(track_id=np.arange(1, out.scene.n_agents + 1, dtype=np.int64))


def undeclared(det: Detections, rng: np.random.Generator) -> Detections:
    return det


@noise_hook(version=1)
def double_first_frame(det: Detections, rng: np.random.Generator) -> Detections:
    """Every detection of frame 0 reported twice (the same box, the same identity): duplicated detections."""
    first = np.flatnonzero(det.scene.agent_frame == 0)
    return det.take(np.sort(np.concatenate([np.arange(det.scene.n_agents), first])))
