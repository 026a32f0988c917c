"""``lyftprep catalog ls | describe | query EXPR``: what is built, and queries over the agent index."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_catalog_options, add_noise_option, add_source_option, source_list
from lyftprep.cli.table import FORMATS, format_table, human_bytes, write_frame
from lyftprep.errors import CatalogError

QUERY_ROWS, QUERY_COLUMNS = 50, 12  # what a terminal shows of a query (--format csv gives everything)


def _add_output_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--format", choices=FORMATS, default="table", help=f"{what} as a table (default), CSV or Parquet")
    p.add_argument("--out", default=None, help="output file (required for parquet)")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("catalog", help="what is built; queries over the sample and agent index")
    add_catalog_options(p)
    csub = p.add_subparsers(dest="catalog_command", metavar="ls|describe|query", required=True)
    ls = csub.add_parser("ls", help="sources and noise settings, built or not, with counts and sizes")
    _add_output_options(ls, "one row per (source, noise setting)")
    add_source_option(ls, help="only these sources; repeatable (default: every source)")
    d = csub.add_parser("describe", help="a source's index: columns, counts, label mix, subsets")
    add_source_option(d, help="the source(s) to describe, one after the other; repeatable (default: the only one)")
    add_noise_option(d, many=False, default="none", help="the noise setting (one; default: none)")
    q = csub.add_parser("query", help="agent rows matching a SQL WHERE expression")
    q.add_argument("expr", help='e.g. "speed_mps > 3 and nn_dist_m < 4"')
    add_source_option(
        q,
        help="a source to query; repeat the flag for several (one table with a 'source' column)",
        one_per_flag=True,
    )
    add_noise_option(q, many=False, default="none", help="the noise setting (one; default: none)")
    for sp in (ls, d, q):
        add_catalog_options(sp, nested=True)
    q.add_argument("--columns", default=None, help="comma-separated columns to output")
    _add_output_options(q, "the rows")
    q.add_argument("--limit", type=int, default=None, help="at most this many rows")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.catalog import Catalog

    cat = Catalog.open(args.catalog, cache=args.cache)
    for name in source_list(args.source) or ():
        cat.config.source(name)  # an unknown name is bad input, named with the catalog's sources
    if args.catalog_command == "ls":
        return _ls(cat, args)
    if args.catalog_command == "describe":
        return _describe(cat, args)
    return _query(cat, args)


def _ls(cat, args: argparse.Namespace) -> int:
    import polars as pl

    from lyftprep.catalog import STATUS_SCHEMA

    df = pl.DataFrame(cat.status(), schema=STATUS_SCHEMA)
    names = source_list(args.source)
    if names:
        df = df.filter(pl.col("source").is_in(names))
    write_frame(df, args.format, args.out, table=ls_table(df) if args.format == "table" else None)
    return 0


def ls_table(status) -> str:
    """Two plain tables: the sources (counts, size on disk), then each source's noise settings."""
    import polars as pl

    sources = status.unique("source", keep="first", maintain_order=True).select(
        "source", "split", pl.col("samples").is_not_null().alias("built"), "samples", "agents", "shards",
        pl.col("source_bytes").map_elements(human_bytes, return_dtype=pl.String).alias("size"), "quarantined",
    )  # fmt: skip
    settings = status.select("source", "noise", "built", pl.col("problem").fill_null(""))
    return format_table(sources) + "\n\n" + format_table(settings)


def _describe(cat, args: argparse.Namespace) -> int:
    for i, source in enumerate(source_list(args.source) or [None]):
        if i:
            print()
        _describe_one(cat, source, args.noise)
    return 0


def _describe_one(cat, source: str | None, noise: str) -> None:
    import polars as pl

    agents = cat.agents(source, noise)
    samples = cat.samples(source, noise)
    print(f"source {cat.source_name(source)}, noise {noise}: {samples.height} samples, {agents.height} agents")
    print("columns:", ", ".join(agents.columns))
    print()
    idx = cat.source_index(source)
    for line in quarantine_lines(idx.quarantined, idx.warnings):
        print(line)
    if idx.quarantined or idx.warnings:
        print()
    labels = agents.group_by("label").len("agents").sort(["agents", "label"], descending=[True, False])
    print(format_table(labels.with_columns((pl.col("agents") / agents.height * 100).round(1).alias("percent"))))
    print()
    fast = agents.filter(pl.col("speed_mps") > 3)
    subsets = pl.DataFrame(
        {
            "subset": ["fast", "dense", "non-dense"],
            "filter": ["speed_mps > 3", "fast and nn_dist_m < 4", "fast and nn_dist_m > 10"],
            "agents": [
                fast.height,
                fast.filter(pl.col("nn_dist_m") < 4).height,
                fast.filter(pl.col("nn_dist_m") > 10).height,
            ],
        }
    )
    print(format_table(subsets))


def quarantine_lines(quarantined: list[dict], warnings: list[str] = ()) -> list[str]:
    """The scenes a build left out, one line each (``catalog describe``, ``verify``), and what it tolerated."""
    lines = [f"warning: {w}" for w in warnings]
    if quarantined:
        lines.append(f"{len(quarantined)} scene(s) quarantined (left out of every index and sample):")
    for r in quarantined:
        where = ", ".join(
            f"{k} {r[k]}" for k in ("scene", "frame", "row") if r.get(k) is not None
        )  # the frame and row of the first bad value, where it has one
        lines.append(f"  store '{r['store']}', {where} ({r['array']}): {r['reason']}")
    return lines


def _query(cat, args: argparse.Namespace) -> int:
    import polars as pl

    names = source_list(args.source) or [None]
    if len(names) == 1:
        df = cat.query(args.expr, names[0], args.noise)
    else:
        df = pl.concat(
            [cat.query(args.expr, n, args.noise).select(pl.lit(n).alias("source"), pl.all()) for n in names],
            how="diagonal_relaxed",
        )
    if args.columns:
        cols = [c.strip() for c in args.columns.split(",")]
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise CatalogError(
                f"option --columns {args.columns!r}", f"unknown column(s) {missing}; columns: {', '.join(df.columns)}"
            )
        df = df.select(cols)
    if args.limit is not None:
        df = df.head(args.limit)
    table = None
    if args.format == "table":
        table = format_table(df, max_rows=QUERY_ROWS, max_cols=QUERY_COLUMNS) + f"\n{df.height} rows"
    write_frame(df, args.format, args.out, table=table)
    return 0
