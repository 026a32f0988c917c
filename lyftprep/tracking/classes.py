"""Tracker classes: which of Lyft's 17 labels a detection is tracked as (TRACKING.md §2).

One function decides it for every consumer (the Kalman tracker, the synthetic noise's partner choice), from a
row's own label probabilities only: the l5kit label filter first, then the row's arg-max label. It never looks
at ``track_id`` (voting over a ground-truth track would leak the identities into the tracker).
"""

from __future__ import annotations

import numpy as np

from lyftprep.labels import DEFAULT_FILTER_THRESHOLD, LABEL_INDEX, N_LABELS, passes_label_filter

# The published tracker's class order (nuScenes' tracking names without ``trailer``, which no Lyft label maps
# to). Within a frame the classes are processed in this order, which fixes the order new IDs are handed out.
TRACKER_CLASSES: tuple[str, ...] = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "truck")
CLASS_INDEX = {name: i for i, name in enumerate(TRACKER_CLASSES)}
NOT_TRACKED = -1

LABEL_TO_CLASS: dict[str, str | None] = {
    "NOT_SET": None,
    "UNKNOWN": None,
    "DONTCARE": None,
    "CAR": "car",
    "VAN": "car",
    "TRAM": "bus",
    "BUS": "bus",
    "TRUCK": "truck",
    "EMERGENCY_VEHICLE": "car",
    "OTHER_VEHICLE": "truck",
    "BICYCLE": "bicycle",
    "MOTORCYCLE": "motorcycle",
    "CYCLIST": "bicycle",
    "MOTORCYCLIST": "motorcycle",
    "PEDESTRIAN": "pedestrian",
    "ANIMAL": "pedestrian",
    "AVRESEARCH_DONTCARE": None,
}


def _label_lut() -> np.ndarray:
    lut = np.full(N_LABELS, NOT_TRACKED, dtype=np.int8)
    for label, cls in LABEL_TO_CLASS.items():
        if cls is not None:
            lut[LABEL_INDEX[label]] = CLASS_INDEX[cls]
    return lut


LABEL_TO_CLASS_INDEX: np.ndarray = _label_lut()  # (17,) int8, -1 = not tracked


def tracker_class(label_probabilities: np.ndarray, threshold: float = DEFAULT_FILTER_THRESHOLD) -> np.ndarray:
    """(N, 17) label probabilities → (N,) int8 index into ``TRACKER_CLASSES``; -1 = not a tracked detection.

    A row is a detection when it passes l5kit's label filter; its class is that of its arg-max label over all 17
    labels (so a row whose largest probability is UNKNOWN is not tracked even when it passes the filter).
    """
    probs = np.asarray(label_probabilities)
    cls = LABEL_TO_CLASS_INDEX[np.argmax(probs, axis=1)] if len(probs) else np.zeros(0, dtype=np.int8)
    return np.where(passes_label_filter(probs, threshold), cls, NOT_TRACKED).astype(np.int8)
