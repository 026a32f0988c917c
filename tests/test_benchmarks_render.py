"""BENCHMARKS.md and the README's headline table are what ``python -m benchmarks.run --render`` makes of the
committed results in ``benchmarks/results/``: nothing in them is typed by hand or left over from a run whose
numbers were not kept. And a goal is met only when the whole spread of its passes clears it."""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _bench(name: str):
    """A ``benchmarks`` module; importing that package pins OMP/BLAS threads in ``os.environ`` (for its scripts),
    which this test process's later tests must not inherit."""
    saved = dict(os.environ)
    try:
        return importlib.import_module(name)
    finally:
        os.environ.clear()
        os.environ.update(saved)


goals, provenance, run = _bench("benchmarks.goals"), _bench("benchmarks.provenance"), _bench("benchmarks.run")
RESULTS, read_results, write_result = provenance.RESULTS, provenance.read_results, provenance.write_result
BENCHES, render = run.BENCHES, run.render


def test_benchmarks_md_and_the_readme_headline_rerender_identically():
    text, readme = render(RESULTS)
    assert text == (REPO / "BENCHMARKS.md").read_text(), "BENCHMARKS.md differs: run python -m benchmarks.run --render"
    assert readme == (REPO / "README.md").read_text(), "README's headline differs: python -m benchmarks.run --render"


def test_every_committed_result_says_where_it_came_from():
    for name, doc in read_results(RESULTS).items():
        p = doc["provenance"]
        assert name in {b.name for b in BENCHES}, name
        assert p["date"] and p["commit"] and "loadavg_start" in p and "loadavg_end" in p, name
        assert len(json.dumps(doc)) < 256 * 1024, f"{name}: a result file should stay small"


def test_a_result_renders_with_its_run_and_a_missing_one_says_since_when(tmp_path):
    (tmp_path / "unmeasured.json").write_text(json.dumps({"map": {"since": "abc1234"}}))
    prov = {"run_id": "2026-01-01 00:00 UTC", "date": "2026-01-01 00:00 UTC", "commit": "0123456789ab",
            "dirty": True, "quick": True, "loadavg_start": [3.0, 2.0, 1.0], "loadavg_end": [4.0, 3.0, 2.0]}  # fmt: skip
    result = {"name": "tracker", "script": "bench_tracker.py", "args": ["--repeats", "2"], "rc": 0, "seconds": 3.0,
              "markdown": "### Speed\n\n| a |\n|---|\n| 1 |", "notes": [], "stderr_tail": "",
              "data": {"targets": [{"issue": 9, "target": "x ≥ 2×", "value": "2.1×", "met": goals.EDGE}]}}  # fmt: skip
    write_result(result, prov, tmp_path)
    readme = "# r\n<!-- benchmarks:headline (rendered by python -m benchmarks.run --render) -->\nold\n"
    readme += "<!-- /benchmarks:headline -->\ntail\n"
    readme += (
        "<!-- study:small (rendered by python -m benchmarks.run --render from docs/study_small/results.json) -->\n"
    )
    readme += "<!-- /study:small -->\n"
    text, new_readme = render(tmp_path, readme=readme)
    assert "| tracker | 2026-01-01 00:00 UTC | 0123456789ab + uncommitted changes | 3.00, 2.00, 1.00 → 4.00," in text
    assert "| map | not measured since abc1234 |" in text and "| build | not measured since ever |" in text
    assert "| 9 | x ≥ 2× | 2.1× | ⚠️ at the edge |" in text
    assert "old" not in new_readme and "<!-- /benchmarks:headline -->\ntail\n" in new_readme
    assert "| x ≥ 2× (9) | 2.1× | ⚠️ at the edge |" in new_readme


@pytest.mark.parametrize(
    ("values", "goal", "at_least", "want"),
    [
        ([15.2, 15.8, 16.4], 15.0, True, goals.MET),
        ([14.6, 15.2, 15.9], 15.0, True, goals.EDGE),  # the loader's runs around its 15× goal
        ([13.0, 14.9], 15.0, True, goals.MISSED),
        ([0.8, 0.9, 1.1], 1.0, False, goals.EDGE),  # a ceiling (ms)
        (24_100, 45_000, False, goals.MET),  # measured once
        ([], 1.0, True, None),
    ],
)
def test_a_goal_is_met_only_when_the_whole_spread_clears_it(values, goal, at_least, want):
    assert goals.judge(values, goal, at_least=at_least) == want


def test_paired_ratios_pair_each_pass_with_its_counterpart_of_the_same_round():
    # round 1: 10/5, 12/4; round 2 lost its numerator (l5kit failed): nothing paired; round 3: 9/3 (extra pass unpaired)
    got = goals.paired_ratios([[10.0, 12.0], [], [9.0]], [[5.0, 4.0], [2.0, 2.0], [3.0, 1.0]])
    assert got == [2.0, 3.0, 3.0]
    assert goals.paired_ratios([[1.0]], [[0.0]]) == []  # a zero denominator is left out, not infinite


def test_build_targets_are_judged_on_the_spread_of_their_passes():
    report = _bench("benchmarks.buildbench.report")
    # one pass per round below the 4x goal: at the edge, whatever the median
    res = {"real": {"ratio_passes": {"build_vs_ego_box": [3.9, 4.6, 5.0]}, "ratios": {"build_vs_ego_box": 4.6}}}
    (t,) = report.targets(res)
    assert t["met"] == goals.EDGE and "min 3.9" in t["value"] and "max 5.0" in t["value"]
    res["real"]["ratio_passes"]["build_vs_ego_box"] = [4.1, 4.6, 5.0]
    assert report.targets(res)[0]["met"] == goals.MET
    # an older saved run with one ratio and no passes: a spread of one
    (t,) = report.targets({"real": {"ratios": {"build_vs_ego_box": 3.0}}})
    assert t["met"] == goals.MISSED and "one pass" in t["value"]


def test_scaling_is_flat_only_when_every_round_is():
    scaling = _bench("benchmarks.buildbench.scaling")

    def runs(rnd: int, last_cpu: float) -> list[dict]:  # CPU-s of 1, 2, 4, 8 scenes: 1 CPU-s a scene, then the last
        return [{"round": rnd, "scenes": n, "workers": 1, "cpu_s": c, "wall_s": c}
                for n, c in ((1, 1.0), (2, 2.0), (4, 4.0), (8, last_cpu))]  # fmt: skip

    flat = scaling.flatness(runs(0, 8.0) + runs(1, 4.0 + 4 * 1.5), [1])["1"]  # growth 1.0 and 1.5 against 1.3
    assert flat["verdict"] == goals.EDGE and flat["cpu_growth_spread"]["n"] == 2
    assert scaling.flatness(runs(0, 8.0) + runs(1, 8.4), [1])["1"]["verdict"] == goals.MET


def test_map_targets_judge_the_crop_and_the_speed_up_on_their_passes():
    def timing(passes):
        return {"median_ms_per_frame": sorted(passes)[len(passes) // 2], "passes_ms_per_frame": passes,
                "frame_p95_ms": 1.0}  # fmt: skip

    dense = {"case": "dense map", "lyftprep_crop": {"nearest": timing([0.8, 0.9, 1.2]), "linear": timing([2.0])},
             "l5kit": {"rasterize": {"median_ms_per_frame": 8.0}},
             "speedup_nearest": {"vs_rasterize": 8.9}, "speedup_nearest_passes": {"vs_rasterize": [7.0, 8.9, 10.0]},
             "speedup_linear": {"vs_rasterize": 4.0}}  # fmt: skip
    crop, speed = run.map_targets({"rows": [dense]})
    assert crop["met"] == goals.EDGE  # one pass of three over 1 ms
    assert speed["met"] == goals.MET and "min 7.0" in speed["value"]


@pytest.mark.slow
def test_every_section_runs_through_benchmarks_run_with_its_quick_options():
    """run.py drops a quick option a script does not offer (scripts change under it); a section whose script lost
    one would silently run its full length, or fail: every listed option must be in the script's ``--help``."""
    import re
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for b in BENCHES:
        script = REPO / "benchmarks" / b.script
        assert script.is_file(), b.script
        res = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, env=env,
                             cwd=REPO, timeout=300)  # fmt: skip
        assert res.returncode == 0, f"{b.script} --help: {res.stderr[-800:]}"
        offered = set(re.findall(r"--[\w-]+", res.stdout))
        wanted = {a for a in [*b.args, *b.quick_args] if a.startswith("--")} | {"--out"}
        assert wanted <= offered, f"{b.script} lacks {sorted(wanted - offered)}"
