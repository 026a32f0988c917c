"""Options several commands share."""

from __future__ import annotations

import argparse


def add_catalog_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--catalog", default="catalog.yaml", help="catalog file (default: ./catalog.yaml)")
    p.add_argument("--cache", default=None, help="cache root (local path or fsspec URL); overrides the catalog's")
