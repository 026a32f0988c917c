"""The dry run's cost model: CPU-seconds and bytes per unit of work, by stage.

A shard task reads and tracks its scenes whole whatever ``frame_stride`` is, so the model counts per agent row
(reading, tracking), per sample (features), per sample and setting (identities) and per task (fixed costs).
Defaults were measured on the real sample scene on the 2-core reference machine (below; BENCHMARKS.md, "Scale",
compares the estimate with builds); once a cache has builds of its own, BUILD.json's measured totals replace them,
so the estimate follows the machine and the data it is run on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# (seconds or bytes) per unit; units: "row" = agent row of a scene read, "sample", "task". Measured by one
# `lyftprep build --workers 1` of the real scene repeated 16 times, the study's features, the default catalog's
# 14 settings (BUILD.json's totals), on the 2-core reference machine.
DEFAULTS: dict[str, float] = {
    "read": 0.72e-6,  # s per agent row: read, decode, validate
    "tracks:none": 0.33e-6,
    "tracks:idswitch": 0.32e-6,
    "tracks:tracker": 5.9e-6,
    # not measured: a detection-noise setting runs its noise, then (at most) a tracker; the tracker's cost until
    # a build of the cache measures its own (BUILD.json)
    "tracks:detection": 5.9e-6,
    "static": 2.9e-3,  # s per sample: rasters, targets, pool, map state, encode
    "identity": 0.08e-3,  # s per sample and setting
    "task": 0.05,  # s per shard task: fixed costs (zarr metadata, Parquet footers, manifests, fsync)
    # bytes of the compact layout (static v6, tracks v3): re-measured the same way on the real scene repeated 4
    # times (were 21,100 / 600 / 2.5 for static v4's per-sample pools, targets and full tracks tables); static v7
    # (the trajectory blocks' two parts) is 27 B a sample less on the real scene (bench_layout_ab), not re-measured
    # here
    "bytes:static": 6_070,  # per sample
    "bytes:identity": 60,  # per sample and setting
    "bytes:tracks": 0.19,  # per agent row and setting
}


@dataclass
class CostModel:
    per_unit: dict[str, float] = field(default_factory=lambda: dict(DEFAULTS))
    calibrated: bool = False

    @classmethod
    def from_state(cls, state) -> CostModel:
        """Defaults, replaced by what earlier builds of this cache measured (BUILD.json ``costs``)."""
        model = cls()
        for name, (seconds, units) in state.costs.items():
            if name in model.per_unit and units > 0:
                model.per_unit[name] = seconds / units
                model.calibrated = True
        return model

    def add_job(self, estimate, job) -> None:
        """Add one shard job's cost to ``estimate`` (an :class:`lyftprep.pipeline.plan.Estimate`)."""
        c, spec = self.per_unit, job.shard
        rows, samples = spec.n_agent_rows, spec.n_samples
        estimate.seconds["read"] += rows * c["read"]
        estimate.seconds["task"] += c["task"]
        for s in job.tracks:
            estimate.seconds[f"tracks:{s.kind}"] += rows * c[f"tracks:{s.kind}"]
            estimate.bytes += rows * c["bytes:tracks"]
        if job.static:
            estimate.seconds["static"] += samples * c["static"]
            estimate.bytes += samples * c["bytes:static"]
        estimate.seconds["identity"] += samples * c["identity"] * len(job.identity)
        estimate.bytes += samples * c["bytes:identity"] * len(job.identity)

    def add_synthetic(self, estimate, spec, samples_per_scene: int, n_shards: int, settings) -> None:
        """A synthetic source not generated yet: sized from its spec (rows as the real sample's density)."""
        rows = spec.scenes * spec.frames * 84  # agent rows per frame of the real sample scene
        self.add_counts(estimate, rows, spec.scenes * samples_per_scene, n_shards, settings)

    def add_counts(self, estimate, rows: int, samples: int, n_shards: int, settings) -> None:
        """A whole source's first build from its counts alone (``lyftprep init``'s estimate, before any plan)."""
        c = self.per_unit
        estimate.seconds["read"] += rows * c["read"]
        estimate.seconds["task"] += n_shards * c["task"]
        estimate.seconds["static"] += samples * c["static"]
        estimate.bytes += samples * c["bytes:static"]
        for s in settings:
            estimate.seconds[f"tracks:{s.kind}"] += rows * c[f"tracks:{s.kind}"]
            estimate.seconds["identity"] += samples * c["identity"]
            estimate.bytes += samples * c["bytes:identity"] + rows * c["bytes:tracks"]


def record_costs(state, job, result) -> None:
    """Fold one finished task's measured seconds and bytes into BUILD.json's running totals."""
    spec = job.shard
    secs = result.seconds
    if "scenes" in secs:
        state.add_cost("read", secs["scenes"], spec.n_agent_rows)
    for s in job.tracks:
        key = f"tracks:{s.name}"
        if key in secs and key in result.ran:
            state.add_cost(f"tracks:{s.kind}", secs[key], spec.n_agent_rows)
            state.add_cost("bytes:tracks", result.bytes.get(key, 0), spec.n_agent_rows)
    if "static" in result.ran:
        state.add_cost("static", secs["static"], spec.n_samples)
        state.add_cost("bytes:static", result.bytes.get("static", 0), spec.n_samples)
    for s in job.identity:
        key = f"identity:{s.name}"
        if key in result.ran:
            state.add_cost("identity", secs[key], spec.n_samples)
            state.add_cost("bytes:identity", result.bytes.get(key, 0), spec.n_samples)
    if "task" in secs:
        overhead = secs["task"] - sum(v for k, v in secs.items() if k != "task")
        state.add_cost("task", max(overhead, 0.0), 1)
