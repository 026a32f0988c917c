"""``lyftprep catalog ls | describe | query EXPR``: what is built, and queries over the agent index."""

from __future__ import annotations

import argparse
import sys

from lyftprep.cli.common import add_catalog_options, add_noise_option
from lyftprep.errors import CatalogError


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("catalog", help="what is built; queries over the sample and agent index")
    add_catalog_options(p)
    csub = p.add_subparsers(dest="catalog_command", metavar="ls|describe|query", required=True)
    ls = csub.add_parser("ls", help="sources and noise settings, built or not, with counts")
    d = csub.add_parser("describe", help="a source's index: columns, counts, label mix, subsets")
    d.add_argument("--source", default=None)
    add_noise_option(d, many=False, default="none", help="the noise setting (one; default: none)")
    q = csub.add_parser("query", help="agent rows matching a SQL WHERE expression")
    q.add_argument("expr", help='e.g. "speed_mps > 3 and nn_dist_m < 4"')
    q.add_argument("--source", default=None)
    add_noise_option(q, many=False, default="none", help="the noise setting (one; default: none)")
    for sp in (ls, d, q):
        add_catalog_options(sp, nested=True)
    q.add_argument("--columns", default=None, help="comma-separated columns to output")
    q.add_argument("--format", choices=("table", "csv", "parquet"), default="table")
    q.add_argument("--out", default=None, help="output file (required for parquet)")
    q.add_argument("--limit", type=int, default=None, help="at most this many rows")
    return p


def run(args: argparse.Namespace) -> int:
    import polars as pl

    from lyftprep.catalog import Catalog

    cat = Catalog.open(args.catalog, cache=args.cache)
    if args.catalog_command == "ls":
        rows = cat.status()
        with pl.Config(tbl_rows=200, tbl_cols=20, tbl_width_chars=160):
            print(pl.DataFrame(rows))
        return 0
    if args.catalog_command == "describe":
        agents = cat.agents(args.source, args.noise)
        samples = cat.samples(args.source, args.noise)
        print(
            f"source {args.source or cat.sources[0]}, noise {args.noise}: {samples.height} samples, "
            f"{agents.height} agents"
        )
        print("columns:", ", ".join(agents.columns))
        with pl.Config(tbl_rows=40):
            print(agents.group_by("label").len().sort("len", descending=True))
            fast = agents.filter(pl.col("speed_mps") > 3)
            print(
                f"fast (speed_mps > 3): {fast.height}; dense among fast (nn_dist_m < 4): "
                f"{fast.filter(pl.col('nn_dist_m') < 4).height}; non-dense (nn_dist_m > 10): "
                f"{fast.filter(pl.col('nn_dist_m') > 10).height}"
            )
        return 0
    df = cat.query(args.expr, args.source, args.noise)
    if args.columns:
        cols = [c.strip() for c in args.columns.split(",")]
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise CatalogError(f"--columns {args.columns!r}", f"unknown column(s) {missing}")
        df = df.select(cols)
    if args.limit is not None:
        df = df.head(args.limit)
    if args.format == "parquet":
        if not args.out:
            raise CatalogError("--format parquet", "needs --out FILE")
        df.write_parquet(args.out)
        print(f"{df.height} rows → {args.out}")
    elif args.format == "csv":
        if args.out:
            df.write_csv(args.out)
            print(f"{df.height} rows → {args.out}")
        else:
            sys.stdout.write(df.write_csv())
    else:
        with pl.Config(tbl_rows=min(df.height, 50), tbl_cols=12, tbl_width_chars=160):
            print(df)
        print(f"{df.height} rows")
    return 0
