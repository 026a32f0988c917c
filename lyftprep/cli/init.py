"""``lyftprep init DATASET_DIR``: a catalog for a folder of l5kit-style data."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_shared_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("init", help="write a catalog for a folder of l5kit-style data (zarr stores, map, meta)")
    p.add_argument("dataset_dir", metavar="DATASET_DIR")
    p.add_argument("--map", default=None, help="semantic_map.pb (default: found in DATASET_DIR)")
    p.add_argument("--meta", default=None, help="meta.json (default: found in DATASET_DIR)")
    p.add_argument("--name", default=None, help="source name when the folder holds one store")
    p.add_argument("--out", default="catalog.yaml", help="catalog file to write (default: ./catalog.yaml)")
    add_shared_option(p, "cache", ".lyftprep/cache", "cache root to record in the catalog (default: .lyftprep/cache)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.init import catalog_for, write_catalog

    doc = catalog_for(args.dataset_dir, args.map, args.meta, args.name, args.cache)
    out = write_catalog(doc, args.out, force=args.force)
    cfg = load_catalog(out)  # what we wrote must read back
    print(f"wrote {out}: {len(cfg.sources)} source(s) ({', '.join(cfg.sources)}), {len(cfg.noise)} noise settings")
    return 0
