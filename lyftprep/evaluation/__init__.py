"""Lyft's own evaluation without l5kit: chopped sets and their agent masks, the ground-truth and prediction CSVs,
and l5kit's multi-modal metrics (L5KIT-CONVENTIONS.md §10).

Imports go one way: ``chop`` and ``metrics`` use ``csv``; nothing here imports the torch side.
"""
