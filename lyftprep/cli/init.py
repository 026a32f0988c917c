"""``lyftprep init DATASET_DIR``: a catalog for a folder of l5kit-style data (the Lyft download's layout first)."""

from __future__ import annotations

import argparse

from lyftprep.cli.common import add_shared_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "init",
        help="write a catalog for a folder of l5kit-style data (zarr stores, map, meta); prints what a build costs",
        description="On the Lyft prediction download's layout (scenes/{sample,train,train_full,validate,test}.zarr, "
        "scenes/mask.npz, semantic_map/, aerial_map/, meta.json, and l5kit's scenes/<stem>_chopped_<N>/ folders) "
        "one source per store, named after its stem, a chopped set after its folder, with its mask.npz and gt.csv; "
        "stores of other names there are listed, not used. train_full is left out of a plain `lyftprep build` "
        "(default_sources); name it with --source.",
    )
    p.add_argument("dataset_dir", metavar="DATASET_DIR")
    p.add_argument("--map", default=None, help="semantic_map.pb (default: found in DATASET_DIR)")
    p.add_argument("--meta", default=None, help="meta.json (default: found in DATASET_DIR)")
    p.add_argument("--name", default=None, help="source name when the folder holds one store")
    p.add_argument("--out", default="catalog.yaml", help="catalog file to write (default: ./catalog.yaml)")
    p.add_argument(
        "--l5kit-config",
        default=None,
        metavar="YAML",
        help="take features: from an l5kit training config (raster_params, model_params); refuses what has no "
        "lyftprep equivalent, naming the key",
    )
    add_shared_option(p, "cache", ".lyftprep/cache", "cache root to record in the catalog (default: .lyftprep/cache)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    return p


_SUMMED = ("scenes", "samples", "bytes", "cpu_s", "files")


def run(args: argparse.Namespace) -> int:
    from lyftprep.cli.table import human_bytes
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.init import SourceCost, catalog_for, estimate_source, write_catalog

    features = None
    if args.l5kit_config:
        from lyftprep.pipeline.l5kit_config import read_l5kit_config

        features = read_l5kit_config(args.l5kit_config)
    doc, found = catalog_for(args.dataset_dir, args.map, args.meta, args.name, args.cache, features=features)
    out = write_catalog(doc, args.out, force=args.force)
    cfg = load_catalog(out)  # what we wrote must read back
    layout = "the Lyft download's layout" if found.download else "a folder of stores"
    print(f"found in {found.root} ({layout}):")
    for name, src in cfg.sources.items():
        extra = "".join(f", {k} {getattr(src, k)}" for k in ("mask", "ground_truth") if getattr(src, k))
        print(f"  source {name:24s} {src.store} ({src.split}{extra})")
    for path in found.unrecognised:
        print(f"  not recognised (no source made): {path}")
    for what, path in (("map", found.map), ("meta", found.meta), ("aerial_map", found.aerial_map)):
        use = " (not used: lyftprep renders the semantic map)" if what == "aerial_map" and path else ""
        print(f"  {what:10s} {path or 'none found'}{use}")
    for note in found.notes:
        print(f"  note: {note}")
    if features is not None:
        print(f"  features from {args.l5kit_config}: " + ", ".join(f"{k} {v}" for k, v in features.items()))
    print(f"cost of a first build of each source ({len(cfg.noise)} noise settings, reference costs):")
    print(f"  {'source':24s} {'scenes':>8s} {'samples':>11s} {'bytes':>9s} {'CPU-hours':>10s} {'files':>10s}  built by")
    default = cfg.default_sources
    costs = {name: estimate_source(name, src.store, cfg.features, cfg.shards, cfg.noise)
             for name, src in cfg.sources.items()}  # fmt: skip
    rows = [
        (c, "default" if default is None or c.name in default else f"--source {c.name} only") for c in costs.values()
    ]
    built = [c for c, how in rows if how == "default"]
    if len(built) > 1:
        rows.append((SourceCost("(plain build)", *(sum(getattr(c, k) for c in built) for k in _SUMMED)), ""))
    for c, how in rows:
        line = f"  {c.name:24s} {c.scenes:8d} {c.samples:11d} {human_bytes(c.bytes):>9s} {c.cpu_s / 3600:10.3g} "
        print(f"{line}{c.files:10d}  {how}".rstrip())
    print(f"wrote {out}: {len(cfg.sources)} source(s) ({', '.join(cfg.sources)}), {len(cfg.noise)} noise settings")
    if default is not None:
        left = [n for n in cfg.sources if n not in default]
        print(f"`lyftprep build` builds {', '.join(default)}; {', '.join(left)} only when named: --source NAME")
    return 0
