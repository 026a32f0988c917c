"""``lyftprep gc``: remove what no fingerprint of the current catalog references (``--dry-run`` lists it)."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_catalog_options, add_source_option, source_list


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "gc",
        help="remove cache files the current catalog no longer references (old parameters, sources, settings)",
        description="Every parameter change writes new outputs beside the old ones; gc removes the outputs, map "
        "rasters and synthetic inputs that no fingerprint of the current catalog references, and files left by "
        "interrupted builds. It refuses to run while a build holds the cache lock.",
    )
    add_catalog_options(p)
    p.add_argument("--dry-run", action="store_true", help="list what would be removed and its size; remove nothing")
    p.add_argument("--list", action="store_true", help="print every file (default: a summary per kind)")
    add_source_option(p, help="only these sources' outputs (maps and inputs are left alone); repeatable")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.cli.table import human_bytes
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.gc import collect_garbage

    cfg = load_catalog(args.catalog, cache=args.cache)
    garbage = collect_garbage(cfg, dry_run=args.dry_run, sources=source_list(args.source))
    verb = "would remove" if args.dry_run else "removed"
    for kind in sorted(garbage.keys):
        print(f"  {kind:20s} {len(garbage.keys[kind]):8d} file(s)  {human_bytes(garbage.bytes[kind]):>9s}")
        if args.list:
            for key in garbage.keys[kind]:
                print(f"    {key}")
    print(f"{verb} {garbage.total_files} file(s), {human_bytes(garbage.total_bytes)} from {cfg.cache}")
    return 0
