"""``lyftprep report``: the study's tables and figures (PNG) from ``lyftprep evaluate`` CSVs."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_shared_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "report",
        help="the study's tables (Markdown) and ADE-vs-noise plots (PNG) from evaluation CSVs",
        description="Tables: noise-free comparison, subsets, identity-switch sweep, switch modes, real tracker. "
        "Figures: ADE against the switch chance, by subset, by mode, by tracker. The report states the evaluation "
        "protocol and, per row, the agents scored and dropped (shared cell, short future); one report, one protocol.",
    )
    p.add_argument("results", nargs="+", help="CSV files written by `lyftprep evaluate --out X.csv`")
    p.add_argument("--out-dir", default="docs/img", help="where the PNGs go (default: docs/img)")
    p.add_argument("--prefix", default="study_", help="PNG name prefix (default: study_)")
    p.add_argument("--markdown", default=None, metavar="FILE", help="also write the tables to this file")
    p.add_argument("--html", default=None, metavar="FILE", help="also write the report as one self-contained HTML page")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results (with the protocol) as JSON")
    p.add_argument("--title", default="Study results")
    p.add_argument("--modes-p", type=float, default=0.01, help="switch chance of the modes table (default: 0.01)")
    p.add_argument(
        "--tracking-scores",
        action="store_true",
        help="also score each noise setting's identities (CLEAR-MOT, IDF1) from the catalog's tracks tables",
    )
    add_shared_option(p, "catalog", "catalog.yaml", "with --tracking-scores: the catalog (default: ./catalog.yaml)")
    add_shared_option(p, "cache", None)
    p.add_argument("--source", default=None)
    return p


def run(args: argparse.Namespace) -> int:
    import polars as pl

    from lyftprep.torch.evaluate import markdown_table
    from lyftprep.torch.report import (
        TRACKING_COLUMNS,
        TRAIN_NOISE,
        Section,
        load_results,
        protocol_text,
        report_markdown,
        report_sections,
        tracking_scores,
        train_eval_sections,
        train_settings,
        write_json,
    )

    df = load_results(args.results)
    # a study's results (several training settings): the paper's tables from the first (``none`` if there), then
    # the train-setting × eval-setting matrix from all of them
    base = df.filter(pl.col(TRAIN_NOISE) == train_settings(df)[0]) if TRAIN_NOISE in df.columns else df
    sections = report_sections(base, args.out_dir, prefix=args.prefix, modes_p=args.modes_p)
    sections += train_eval_sections(df, args.out_dir, prefix=args.prefix)
    text, pngs = report_markdown(args.title, df, sections), [p for sec in sections for p in sec.figures]
    if args.tracking_scores:
        from lyftprep.catalog import Catalog

        cat = Catalog.open(args.catalog, cache=args.cache)
        settings = [n for n in df["noise"].unique().to_list() if n != "none"]
        scores = tracking_scores(cat, args.source, settings)
        table = markdown_table(scores.select(list(TRACKING_COLUMNS)))
        text += "\n## Tracking scores of the noise settings\n\n" + table + "\n"
        sections.append(Section("Tracking scores of the noise settings", scores.select(list(TRACKING_COLUMNS))))
    print(text)
    if args.json:
        write_json(df, args.json)
    if args.html:
        from lyftprep.torch.report_html import write_report_html

        write_report_html(args.html, args.title, protocol_text(df), sections)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write(text + "\n")
    for p in pngs:
        print(f"wrote {p}")
    return 0
