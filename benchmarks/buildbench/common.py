"""What the build benchmark's parts share: the catalogs they write, the l5kit baseline runs and how they are pooled."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

from benchmarks import REPO, SAMPLE_DIR, median


def _quiet(*_args, **_kwargs) -> None:
    pass


def default_catalog_parts() -> tuple[dict, list[str]]:
    """The repo catalog's feature parameters (as YAML values) and its noise settings, expanded."""
    from lyftprep.pipeline.config import load_catalog

    cfg = load_catalog(REPO / "catalog.yaml", cache=tempfile.gettempdir())
    features = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.features.to_dict().items()}
    return features, cfg.noise_names


def write_catalog(path: Path, cache: Path, source: str, spec: dict, features: dict, noise: list[str]) -> Path:
    doc = {
        "version": 1,
        "cache": str(cache),
        "sources": {source: spec},
        "features": features,
        "noise": {"seed": 0, "settings": list(noise)},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _frame_spec(frames) -> str:
    frames = [int(f) for f in frames]
    if frames == list(range(frames[0], frames[-1] + 1)):
        return f"{frames[0]}-{frames[-1]}"
    return ",".join(str(f) for f in frames)


def run_l5kit(py: Path, frames: str, repeats: int, agents: bool, tmp: Path) -> dict | None:
    """One l5kit_baseline.py run (its own warm-up pass, then ``repeats`` timed passes); None on failure."""
    out = tmp / "l5kit.json"
    cmd = [str(py), str(REPO / "benchmarks" / "l5kit_baseline.py"), str(SAMPLE_DIR / "single_scene.zarr")]
    cmd += ["--frames", frames, "--repeats", str(repeats), "--warmup", "1", "--out", str(out)]
    cmd += ["--map", str(SAMPLE_DIR / "maps" / "map_a.pb"), "--meta", str(SAMPLE_DIR / "meta.json")]
    cmd += ["--max-agent-items", "100"] if agents else ["--no-agents"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not out.exists():
        print(f"(l5kit round failed, rc {res.returncode}: {res.stderr.strip()[-500:]})", file=sys.stderr)
        return None
    return json.loads(out.read_text())


def _pool_l5kit(rounds: list[dict]) -> dict:
    """Median ms per item over every timed pass of every round, per l5kit measurement."""
    out: dict = {}
    for key in ("ego_getitem_box_debug", "box_rasterize", "semantic_rasterize", "ego_getitem_semantic_debug",
                "agent_getitem_box_debug"):  # fmt: skip
        walls, cpus, n = [], [], None
        for r in rounds:
            m = r["results"].get(key)
            if m:
                walls += m["wall_s_per_repeat"]
                cpus += m["cpu_s_per_repeat"]
                n = m["n_items"]
        if n:
            out[key] = {
                "what": next(r["results"][key]["what"] for r in rounds if key in r["results"]),
                "n_items": n,
                "passes": len(walls),
                "ms_per_item": 1e3 * median(walls) / n,
                "cpu_ms_per_item": 1e3 * median(cpus) / n,
                "wall_s_per_pass": walls,
            }
    init = [r["results"]["agent_dataset_init"] for r in rounds if "agent_dataset_init" in r["results"]]
    if init:
        out["agent_dataset_init"] = init[0]
    return out
