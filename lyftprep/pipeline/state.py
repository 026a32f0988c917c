"""``BUILD.json`` (what the builds completed, and what their stages cost) and the failure ledger.

The fingerprint of every complete output is recorded, so planning an unchanged catalog needs one listing per
stage folder and no manifest read; the costs measured by earlier builds calibrate the dry run's estimate.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS

STATE_VERSION = 2


@dataclass
class BuildState:
    sources: dict = field(default_factory=dict)  # source -> shard -> {"static": fp, "tracks": {}, "identity": {}}
    costs: dict = field(default_factory=dict)  # cost name -> [seconds, units] summed over builds
    catalog: str | None = None
    # source -> shard -> quarantine records of the scenes its last build left out (lyftprep.pipeline.plan)
    quarantine: dict = field(default_factory=dict)
    warnings: dict = field(default_factory=dict)  # source -> what its stores lack and the build tolerated

    @classmethod
    def load(cls, fs: CacheFS) -> BuildState:
        doc = fs.read_json(layout.BUILD_STATE) or {}
        if doc.get("version") != STATE_VERSION:
            return cls()  # an older layout's state: planning reads manifests instead
        return cls(
            doc.get("sources", {}),
            doc.get("costs", {}),
            doc.get("catalog"),
            doc.get("quarantined", {}),
            doc.get("warnings", {}),
        )

    def save(self, fs: CacheFS) -> None:
        fs.write_json(
            layout.BUILD_STATE,
            {
                "version": STATE_VERSION,
                "sources": self.sources,
                "costs": self.costs,
                "catalog": self.catalog,
                "quarantined": self.quarantine,
                "warnings": self.warnings,
            },
        )

    def quarantined(self, source: str) -> dict[str, list[dict]]:
        """{shard: its quarantined scenes' records} of a source's last build."""
        return self.quarantine.get(source, {})

    def set_quarantined(self, source: str, records: list[dict]) -> None:
        by_shard: dict[str, list[dict]] = {}
        for r in records:
            by_shard.setdefault(r["shard"], []).append(r)
        self.quarantine[source] = by_shard

    def _shard(self, source: str, shard: str) -> dict:
        return self.sources.setdefault(source, {}).setdefault(shard, {"tracks": {}, "identity": {}})

    def recorded(self, source: str, shard: str, stage: str, setting: str | None) -> str | None:
        rec = self.sources.get(source, {}).get(shard)
        if rec is None:
            return None
        return rec.get("static") if setting is None else rec.get(stage, {}).get(setting)

    def record(self, source: str, shard: str, stage: str, setting: str | None, fp: str | None) -> None:
        rec = self._shard(source, shard)
        if setting is None:
            rec[stage] = fp
        else:
            rec.setdefault(stage, {})[setting] = fp

    def add_cost(self, name: str, seconds: float, units: float) -> None:
        s, u = self.costs.get(name, [0.0, 0.0])
        self.costs[name] = [s + float(seconds), u + float(units)]


def append_ledger(fs: CacheFS, failures: list[dict]) -> None:
    """One JSON line per failed (source, shard, stage) in ``ledger.jsonl``, with the error and message (and
    one per quarantined scene, ``"kind": "quarantine"``, each time a build publishes its source's index)."""
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
    if failures:  # one append: on an object store each is a read and a write of the whole ledger
        fs.append_line(layout.LEDGER, "\n".join(json.dumps({"time": stamp, **f}) for f in failures))
