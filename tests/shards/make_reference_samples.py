"""Freeze the samples of the layout as it was before the compact cache (issue 24) as per-key sha256 digests.

Run once with the code whose samples are the reference (``python -m tests.shards.make_reference_samples``);
``test_layout_equality.py`` rebuilds the same catalogs with the current code and compares every key of every
sample, form and noise setting. Digests, not arrays: the dense images are megabytes a sample, and equality bit
for bit is what is asserted (dtype, shape and bytes of each key).
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
OUT = Path(__file__).resolve().parent / "reference"
FORMS = tuple((inputs, compact) for inputs in ("trackfree", "hybrid", "trackbased") for compact in (False, True))

# the study's features (512², P = 11, F = 50) at a frame stride that keeps the reference small
FEATURES = """\
features:
  raster_size_px: [512, 512]
  pixel_size_m: 0.25
  ego_center: [0.5, 0.5]
  history_steps: 11
  future_steps: 50
  output_grid: 128
  filter_threshold: 0.5
  min_history_frames: 1
  min_future_frames: 1
  frame_stride: {stride}
"""


def settings() -> list[str]:
    """Every noise setting of the repo's catalog.yaml (14), in its order."""
    from lyftprep.pipeline.config import load_catalog

    return load_catalog(REPO / "catalog.yaml").noise_names


def catalog_text(kind: str, shared: Path) -> str:
    names = settings()
    if kind == "real":
        data = shared / "data" / "lyft-sample"
        source = (
            f"  real:\n    store: {data / 'single_scene.zarr'}\n    map: {data / 'maps' / 'map_a.pb'}\n"
            f"    meta: {data / 'meta.json'}\n    split: train\n"
        )
        stride = 10
    else:
        source = "  sample:\n    synthetic: {scenes: 2, seed: 0, frames: 60}\n    split: train\n"
        stride = 3
    noise = "noise:\n  seed: 0\n  settings:\n" + "".join(f"    - {n}\n" for n in names)
    return f"version: 1\ncache: cache\nsources:\n{source}{FEATURES.format(stride=stride)}{noise}"


def build(kind: str, folder: Path, shared: Path) -> Path:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    path = folder / f"{kind}.yaml"
    path.write_text(catalog_text(kind, shared))
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *a: None)
    if report.failures:
        raise RuntimeError(f"{kind}: build failed: {report.failures[0]}")
    return path


def digest_update(h, value) -> None:
    a = np.asarray(value)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(np.ascontiguousarray(a).tobytes())


def sample_digests(catalog_path: Path) -> dict:
    """{setting: {form: {key: digest over every sample}}} (and ``n`` samples): a key's sha256 over the dtype,
    shape and bytes of its value in each sample in order, so a mismatch names the setting, form and key."""
    from lyftprep.catalog import Catalog
    from lyftprep.shards.samples import SampleReader

    cat = Catalog.open(str(catalog_path))
    out: dict = {}
    for noise in settings():
        out[noise] = {}
        for inputs, compact in FORMS:
            reader = SampleReader(cat, None, noise, inputs=inputs, compact=compact)
            hashes: dict = {}
            for i in range(len(reader)):
                for k, v in reader.read(i).items():
                    digest_update(hashes.setdefault(k, hashlib.sha256()), v)
            row = {k: h.hexdigest()[:32] for k, h in sorted(hashes.items())}
            row["n"] = len(reader)
            out[noise][f"{inputs}{'-compact' if compact else ''}"] = row
    return out


def main() -> int:
    from tests.conftest import SHARED

    kinds = ["sample"] + (["real"] if (SHARED / "data" / "lyft-sample" / "single_scene.zarr").is_dir() else [])
    OUT.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lyftprep-reference-") as tmp:
        for kind in kinds:
            path = build(kind, Path(tmp), SHARED)
            (OUT / f"{kind}.json").write_text(json.dumps(sample_digests(path), indent=0, sort_keys=True))
            print(f"{kind}: written", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
