"""Lyft perception labels and l5kit's label filter (``filter_agents_threshold``)."""

from __future__ import annotations

import numpy as np

PERCEPTION_LABELS: tuple[str, ...] = (
    "PERCEPTION_LABEL_NOT_SET",
    "PERCEPTION_LABEL_UNKNOWN",
    "PERCEPTION_LABEL_DONTCARE",
    "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN",
    "PERCEPTION_LABEL_TRAM",
    "PERCEPTION_LABEL_BUS",
    "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE",
    "PERCEPTION_LABEL_OTHER_VEHICLE",
    "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE",
    "PERCEPTION_LABEL_CYCLIST",
    "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN",
    "PERCEPTION_LABEL_ANIMAL",
    "AVRESEARCH_LABEL_DONTCARE",
)
N_LABELS = len(PERCEPTION_LABELS)
LABEL_INDEX = {name.removeprefix("PERCEPTION_LABEL_"): i for i, name in enumerate(PERCEPTION_LABELS)}
LABEL_INDEX["AVRESEARCH_DONTCARE"] = 16

# l5kit's PERCEPTION_LABELS_TO_KEEP: CAR .. ANIMAL (indices 3..15).
KEEP_LABEL_INDICES = np.arange(3, 16)

DEFAULT_FILTER_THRESHOLD = 0.5


def short_label(index: int) -> str:
    """``CAR`` for index 3, ``AVRESEARCH_LABEL_DONTCARE`` for 16."""
    return PERCEPTION_LABELS[index].removeprefix("PERCEPTION_LABEL_")


def passes_label_filter(label_probabilities: np.ndarray, threshold: float = DEFAULT_FILTER_THRESHOLD) -> np.ndarray:
    """l5kit's filter: ``sum(p[CAR..ANIMAL]) > threshold`` (strict), for (N, 17) probabilities → (N,) bool.

    Summed in float32 like l5kit (``label_probabilities`` is float32 there too).
    """
    probs = np.asarray(label_probabilities)
    return probs[:, KEEP_LABEL_INDICES].sum(axis=1) > threshold
