"""The committed results of benchmark runs: ``benchmarks/results/<name>.json``, one per script, with provenance.

Every run of ``python -m benchmarks.run`` writes, per script it runs, the script's JSON together with where it
came from: the date, the commit (and whether the tree had uncommitted changes), the machine and its load
average before and after, the arguments, and the run it belonged to. ``BENCHMARKS.md`` and the README's headline
table are rendered from these files only (``--render``), so what they say can be re-rendered and checked.
A section with no file says since which commit it has not been measured (``unmeasured.json``).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from benchmarks import REPO

RESULTS = REPO / "benchmarks" / "results"
UNMEASURED = "unmeasured.json"  # {name: {"since": commit, "why": text}} for sections without a result file
FORMAT = 1
# what a run itself writes (its results, the rendered documents, bench_scale's figure): a change there does not
# make the code that measured "uncommitted changes" (else every section after the first of a run would say so)
OUTPUTS = ("benchmarks/results", "BENCHMARKS.md", "README.md", "docs/img")


def git_commit(repo: Path = REPO) -> dict:
    """The checkout's commit (short) and whether tracked files other than a run's ``OUTPUTS`` differ from it;
    unknown outside a checkout."""
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()  # fmt: skip
        dirty = bool(subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--",
                                     ".", *(f":(exclude){p}" for p in OUTPUTS)],
                                    capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return {"commit": "unknown", "dirty": None}
    return {"commit": commit, "dirty": dirty}


def provenance(run_id: str, machine: dict, quick: bool, loadavg_end: list[float], commit: dict) -> dict:
    """``machine`` and ``commit`` (:func:`git_commit`) as they were when the script started."""
    return {
        "format": FORMAT,
        "run_id": run_id,
        "date": machine["date"],
        **commit,
        "quick": quick,
        "loadavg_start": machine.get("loadavg"),
        "loadavg_end": loadavg_end,
        "machine": machine,
    }


def write_result(result: dict, prov: dict, folder: Path = RESULTS) -> Path:
    """Save one script's result (as ``run.py`` collects it) with its provenance; small: the script's JSON, its
    Markdown and notes."""
    folder.mkdir(parents=True, exist_ok=True)
    keep = {k: v for k, v in result.items() if k != "stderr_tail" or v}
    path = folder / f"{result['name']}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"provenance": prov, **keep}, indent=1, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)
    return path


def read_results(folder: Path = RESULTS) -> dict[str, dict]:
    """{script name: saved result} of every result file in ``folder``."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        if path.name == UNMEASURED:
            continue
        doc = json.loads(path.read_text())
        if "provenance" not in doc or "name" not in doc:
            raise ValueError(f"{path}: not a benchmark result (no provenance or name)")
        out[doc["name"]] = doc
    return out


def read_unmeasured(folder: Path = RESULTS) -> dict[str, dict]:
    path = folder / UNMEASURED
    return json.loads(path.read_text()) if path.is_file() else {}
