"""``lyftprep verify``: every shard of every built source and setting against its manifest."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_catalog_options


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("verify", help="check every shard against its manifest (counts, sizes, hashes)")
    add_catalog_options(p)
    p.add_argument("--quick", action="store_true", help="sizes only, no hashes")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.catalog import Catalog
    from lyftprep.pipeline.verify import verify_catalog

    cat = Catalog.open(args.catalog, cache=args.cache)
    problems, checked = verify_catalog(cat, deep=not args.quick)
    for p in problems:
        print(f"FAULT {p.folder}: {p.problem}")
    print(f"checked {checked} folder(s): {len(problems)} fault(s)")
    return 2 if problems else 0  # a damaged cache is bad input to every reader (CONTRACT.md: exit code 2)
