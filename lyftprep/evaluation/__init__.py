"""Lyft's own evaluation without l5kit: chopped sets and their agent masks, the ground-truth and prediction CSVs,
and l5kit's multi-modal metrics (L5KIT-CONVENTIONS.md §10).

Imports go one way: ``chop`` and ``metrics`` use ``csv``; nothing here imports the torch side.
"""

# l5kit's evaluation defaults (evaluation/chop_dataset.py MIN_FUTURE_STEPS; the notebooks' validate_chopped_100)
FRAMES_TO_COPY = 100
GT_FRAMES = 50
MIN_FUTURE_FRAMES = 10
THRESHOLD = 0.5
