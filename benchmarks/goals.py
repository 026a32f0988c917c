"""Every benchmark goal in one place, and how a measured spread is judged against one.

A goal is judged on the spread of what was measured over passes, never on one number: **met** when the whole
spread (its worst pass) clears the goal, **not met** when none of it does (its best pass misses), and **at the
edge** otherwise — the machine's noise decides, so the run proves neither. One value (a figure measured once,
such as bytes on disk) is a spread of one.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable

MET, EDGE, MISSED = "met", "at the edge", "not met"

# issue 3: map crops
MAP_CROP_MS = 1.0  # ms per frame, one core, whatever the density
MAP_VS_L5KIT = 5.0  # × l5kit's SemanticRasterizer.rasterize on the dense map

# issue 4: the build
BUILD_VS_L5KIT = 4.0  # × l5kit's box-only EgoDataset.__getitem__, one core
NONE_SAMPLE_BYTES = 45_000  # one `none` sample on disk
EXTRA_SETTING_BYTES = 2_000  # each further noise setting, per sample

# issue 6: the cache against the raw data, and a flat per-scene build cost
CACHE_VS_RAW = 1.0
FLAT_MARGINAL_GROWTH = 1.3  # the last doubling's marginal CPU per scene ÷ the earlier doublings' median

# issue 12: the CLI path and the loader
CLI_VS_IN_PROCESS = 1.15  # CLI marginal CPU per frame ÷ the in-process figure
CLI_VS_L5KIT = 6.0  # `none` via the CLI × l5kit's box-only sample
ALL_SETTINGS_VS_NONE = 2.0  # the default catalog's 14 settings ÷ `none` alone
LOADER_VS_L5KIT = {"trackfree compact": 15.0, "hybrid compact": 15.0, "trackbased compact": 15.0}
# older saved loader runs (issue 7's shape): per input kind
LOADER_VS_L5KIT_V7 = {"trackfree": 15.0, "hybrid": 15.0, "trackbased": 6.0}

# issue 11: scale
SCALE = {
    "files_per_scene": 10,  # files + folders per scene at 14 settings of full-length scenes
    "train_full_inodes": 1_500_000,
    "du_vs_bytes": 1.1,
    "task_overhead_fraction": 0.05,
    "rss_per_sample": 100,
    "random_vs_within": 0.9,
    "plan_s_train": 15.0,
    "estimate_within": 2.0,
    "query_s": 2.0,
    "fds": 256,
}


# issue 25: epochs from a bucket ten times the local cache, shard-aware order (ceilings)
BUCKET_EPOCH = {"fetched": 1.1, "vs_warm": 1.5}  # shard bytes fetched / read; epoch time / a warm local epoch's

# issue 26: detection-noise settings in the cache (ceilings; benchmarks/perception_cache.py)
DETECTION_SETTING = {
    "bytes": 3_000,  # B a sample per setting, every file of its folders
    "build_vs_none": 0.6,  # its tracks + identity stages per frame ÷ a `none` build's (added to a built cache)
    "loading_vs_none": 1.0,  # loading CPU a sample, compact, shuffled ÷ `none`'s
}


def spread(values: Iterable[float]) -> dict[str, float] | None:
    """min / median / max of the passes (None when there are none)."""
    vals = sorted(float(v) for v in values if v is not None)
    if not vals:
        return None
    return {"min": vals[0], "median": statistics.median(vals), "max": vals[-1], "n": len(vals)}


def paired_ratios(numerator: Iterable[Iterable[float]], denominator: Iterable[Iterable[float]]) -> list[float]:
    """One ratio per pass: pass *i* of round *r* of the numerator over pass *i* of round *r* of the denominator.

    Rounds alternate the two sides, so a pass is paired with its counterpart measured minutes from it (the same
    spell of the machine's load); passes without a counterpart, or with a zero denominator, are left out."""
    out = []
    for num, den in zip(numerator, denominator):
        out += [a / b for a, b in zip(num, den) if a is not None and b is not None and b > 0]
    return out


def judge(values: Iterable[float] | float | None, goal: float, at_least: bool = True) -> str | None:
    """MET, EDGE or MISSED for ``values`` (the passes, or one number) against ``goal``; None: not measured.

    ``at_least``: the goal is a floor (a speed-up), else a ceiling (milliseconds, bytes, a ratio of costs)."""
    s = spread([values] if isinstance(values, int | float) else (values or []))
    if s is None:
        return None
    worst, best = (s["min"], s["max"]) if at_least else (s["max"], s["min"])
    clears = (lambda v: v >= goal) if at_least else (lambda v: v <= goal)
    if clears(worst):
        return MET
    return EDGE if clears(best) else MISSED


def verdict_of(met: bool | str | None) -> str | None:
    """A target's verdict from its ``met`` field: a verdict string, or an older run's boolean."""
    if met is None or isinstance(met, str):
        return met
    return MET if met else MISSED


def spread_text(s: dict | None, fmt: str = "{:.1f}", unit: str = "×") -> str:
    """ "16.4× (min 15.9, median 16.4, max 16.8 over 9 passes)"-style text of a spread."""
    if s is None:
        return "not measured"
    mid = fmt.format(s["median"]) + unit
    if s["n"] == 1:
        return f"{mid} (one pass)"
    return f"{mid} (min {fmt.format(s['min'])}, median {fmt.format(s['median'])}, max {fmt.format(s['max'])} over " \
        f"{s['n']} passes)"  # fmt: skip
