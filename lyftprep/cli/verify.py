"""``lyftprep verify``: everything a reader trusts (indices, shards, tracks, map raster) against its manifest."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_catalog_options, add_noise_option, add_source_option, noise_list, source_list

EXIT_OK, EXIT_FAULT, EXIT_NOT_BUILT = 0, 2, 3

EPILOG = """\
exit codes:
  0  everything checked is intact (settings never built are listed as NOT BUILT but are not faults)
  2  a fault: a file corrupt, missing although a manifest lists it, not listed, or a folder an index names
     missing; the output names each file and what to run
  3  nothing was damaged, but something asked for is not built: a setting named with --noise (or its source),
     or a source named with --source, or, without either, the whole cache; the output says which
     `lyftprep build` builds it
"""


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "verify",
        help="check everything a reader trusts against its manifest (counts, sizes, hashes)",
        description="Check every built source's index, static shards, map raster and (for each noise setting, or "
        "only those named with --noise) its index, identity and tracks shards against their manifests. A setting "
        "never built is reported apart (NOT BUILT), not as a fault.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_catalog_options(p)
    p.add_argument("--quick", action="store_true", help="sizes only, no hashes")
    add_noise_option(p, many=True, help="check only these noise settings (and what they read); repeatable")
    add_source_option(p, help="check only these sources; repeatable (default: every source)")
    return p


def run(args: argparse.Namespace) -> int:
    from lyftprep.catalog import Catalog
    from lyftprep.cli.catalog import quarantine_lines
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.verify import verify_catalog

    cat = Catalog(load_catalog(args.catalog, cache=args.cache).selected(source_list(args.source)))
    noise = noise_list(args.noise)
    report = verify_catalog(cat, noise, deep=not args.quick)
    for p in report.faults:
        print(f"FAULT {p.where}: {p.problem}")
    for nb in report.not_built:
        print(f"NOT BUILT {nb}")
    for source, (quarantined, warnings) in report.left_out.items():
        lines = quarantine_lines(quarantined, warnings)
        if quarantined:  # not a fault: the build left them out on purpose and says so
            lines[len(warnings)] = f"QUARANTINED source {source}: {len(quarantined)} scene(s) left out of its index:"
        for line in lines:
            print(line)
    print(f"checked {report.checked} output(s): {len(report.faults)} fault(s), {len(report.not_built)} not built")
    if report.faults:
        if report.damaged and cat.fs.is_remote:
            print("to repair: delete what vouches for the damaged files (these objects, or every object under these "
                  "prefixes), then rebuild:")  # fmt: skip
            for d in report.damaged:
                print(f"  {d}")
        elif report.damaged:
            print("to repair: remove what vouches for the damaged files (their manifest, or the folder), then rebuild:")
            print("  rm -r " + " ".join(f"'{d}'" for d in report.damaged))
        print(f"  {cat.config.command()}")
        return EXIT_FAULT  # a damaged cache is bad input to every reader (CONTRACT.md: exit code 2)
    if report.not_built and (noise or source_list(args.source) or report.checked == 0):
        print("not built: " + "; ".join(str(nb) for nb in report.not_built))
        return EXIT_NOT_BUILT
    return EXIT_OK
