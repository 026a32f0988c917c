"""Verification of a built cache: indices and every shard they name, against their manifests."""

from __future__ import annotations

import json
import os

from lyftprep.errors import CacheError
from lyftprep.pipeline.publish import VerifyProblem, read_manifest, verify_folder


def verify_catalog(cat, deep: bool = True) -> tuple[list[VerifyProblem], int]:
    """(problems, folders checked) for every source and noise setting the catalog declares."""
    problems: list[VerifyProblem] = []
    checked = 0
    for source in cat.sources:
        try:
            idx = cat.source_index(source)
        except CacheError as exc:
            problems.append(VerifyProblem(f"source {source}", exc.problem))
            continue
        problems += verify_folder(idx.folder, deep)
        checked += 1
        for shard, info in sorted(idx.shards.items()):
            folder = cat.static_shard(source, shard)
            checked += 1
            found = verify_folder(folder, deep)
            problems += found
            m = read_manifest(folder)
            if not found and m is not None and m["fingerprint"] != info["fingerprint"]:
                problems.append(VerifyProblem(folder, "fingerprint differs from the index's"))
        for noise in cat.noise_settings:
            try:
                nfolder = cat.noise_folder(source, noise)
            except CacheError as exc:
                problems.append(VerifyProblem(f"source {source}, noise {noise}", exc.problem))
                continue
            problems += verify_folder(nfolder, deep)
            checked += 1
            with open(os.path.join(nfolder, "shards.json")) as fh:
                shards = json.load(fh)["shards"]
            for shard, info in sorted(shards.items()):
                for folder, fp in (
                    (cat.identity_shard(source, noise, shard), info["fingerprint"]),
                    (cat.tracks_shard(source, noise, shard), info["tracks_fingerprint"]),
                ):
                    checked += 1
                    found = verify_folder(folder, deep)
                    problems += found
                    m = read_manifest(folder)
                    if not found and m is not None and m["fingerprint"] != fp:
                        problems.append(VerifyProblem(folder, "fingerprint differs from the index's"))
    return problems, checked
