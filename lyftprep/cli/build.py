"""``lyftprep build``: build every shard the catalog declares (or only the named noise settings)."""

from __future__ import annotations

import argparse
import dataclasses

from lyftprep.cli.common import add_catalog_options, add_noise_option, add_source_option, noise_list, source_list
from lyftprep.errors import BadInputError, BuildError, StoreError


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("build", help="build the catalog's shards (resumable; rebuilds only what changed)")
    add_catalog_options(p)
    add_noise_option(p, many=True, help="only these noise settings (plus what they need); repeatable")
    add_source_option(p, help="only these sources; repeatable (default: the catalog's default_sources, else all)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--workers", type=int, default=None, help="embedded cluster size (default: one per core)")
    p.add_argument("--dry-run", action="store_true", help="show the stages that would run and estimates; build nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--strict",
        action="store_true",
        help="a scene that fails validation fails the build (exit 2, naming it) instead of being left out and "
        "listed (quarantine); also `strict: true` in the catalog",
    )
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import describe_plan, run_build

    full = load_catalog(args.catalog, cache=args.cache)
    cfg = full.selected(source_list(args.source), default=True)
    if args.strict:
        cfg = dataclasses.replace(cfg, strict=True)
    noise = noise_list(args.noise)
    left_out = [n for n in full.sources if n not in cfg.sources]
    if left_out:
        print(
            f"sources: {', '.join(cfg.sources)}; not built: {', '.join(left_out)} "
            f"(name them with --source NAME to build them)"
        )
    if args.dry_run:
        report = run_build(cfg, noise=noise, dry_run=True)
        print(f"dry run of {cfg.path} (cache {cfg.cache}):")
        for line in describe_plan(report.plan):
            print(line)
        return 0
    print(f"building {cfg.path} into {cfg.cache}")
    report = run_build(cfg, noise=noise, scheduler=args.scheduler, workers=args.workers, progress=not args.no_progress)
    if report.failures:
        for f in report.failures:
            print(
                f"  FAILED {f['source']} shard {f['shard']} (scenes {f['scenes']}) stage {f['stage']}: {f['message']}"
            )
        print(f"{len(report.failures)} failure(s), recorded in the ledger ({cfg.cache}/ledger.jsonl); rerun to retry")
        if all(f["bad_input"] for f in report.failures):
            raise StoreError("build", f"{len(report.failures)} shard(s) have bad input (see above)")
        raise BuildError(f"{len(report.failures)} shard stage(s) failed")
    if report.n_quarantined:
        by_source = ", ".join(f"{s} {len(r)}" for s, r in report.quarantined.items() if r)
        first = next(r for rs in report.quarantined.values() for r in rs)
        print(
            f"{report.n_quarantined} scene(s) quarantined (left out of every index and sample: {by_source}; the first: "
            f"store '{first['store']}', scene {first['scene']}: {first['reason']})"
        )
        for source, records in report.quarantined.items():
            if records:
                shown = cfg.command("catalog describe").strip("`")
                print(f"  the list of {source}'s: `{shown} --source {source}` (also in BUILD.json and the ledger)")
    if report.nothing_to_do:
        print(f"nothing to do: every shard is up to date ({report.seconds:.1f} s)")
    else:
        print(f"done in {report.seconds:.1f} s")
    return 0


__all__ = ["BadInputError", "add_parser", "run"]
