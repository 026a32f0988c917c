#!/usr/bin/env python
"""Write l5kit 1.5.0's ``create_chopped_dataset`` outputs for lyftprep's chopping and evaluation tests.

Run with the l5kit reference venv's python (``benchmarks/l5kit_venv.sh``), never with lyftprep's venv. The
inputs are made with lyftprep's venv first (deterministic: the real scene repeated, and a synthetic store):

    .venv/bin/python -c "from lyftprep.synth.repeat import repeat_store; \
        repeat_store('../shared/data/lyft-sample/single_scene.zarr', '/tmp/chopgen/real3/validate.zarr', 3)"
    .venv/bin/lyftprep synth --out /tmp/chopgen/synth --scenes 4 --seed 0
    $L5KIT_PY tests/golden/make_l5kit_chop.py /tmp/chopgen/real3/validate.zarr tests/golden/l5kit_chop/real3
    $L5KIT_PY tests/golden/make_l5kit_chop.py /tmp/chopgen/synth/scenes.zarr tests/golden/l5kit_chop/synth4

Each store is copied to a temporary folder first (l5kit writes ``agents_mask/<threshold>`` into the store it
chops). The output folder receives what l5kit writes (``<stem>_chopped_<N>/``: the chopped store, ``mask.npz``,
``gt.csv``), l5kit's agents mask of the unchopped store (``agents_mask.npz``) and ``meta.json`` (versions, the
arguments). This script only imports and calls l5kit; it contains no l5kit code.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

# l5kit 1.5.0 still uses the aliases numpy >= 1.24 removed; restore them before importing l5kit.
np.int = int  # type: ignore[attr-defined]  # noqa: NPY001
np.bool = bool  # type: ignore[attr-defined]
np.float = float  # type: ignore[attr-defined]  # noqa: NPY001

import l5kit  # noqa: E402
import zarr  # noqa: E402  (zarr 2.x inside the l5kit venv)
from l5kit.evaluation import create_chopped_dataset  # noqa: E402

FRAMES, GT_FRAMES, MIN_FUTURE, THRESHOLD = 100, 50, 10, 0.5


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / Path(args.store).name
        shutil.copytree(args.store, src)
        dest = Path(create_chopped_dataset(str(src), THRESHOLD, FRAMES, GT_FRAMES, MIN_FUTURE))
        target = out / dest.name
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(dest, target)
        agents_mask = np.asarray(zarr.convenience.load(str(src / f"agents_mask/{THRESHOLD}")))
        np.savez_compressed(out / "agents_mask.npz", agents_mask=agents_mask)
    meta = {
        "l5kit": l5kit.__version__,
        "numpy": np.__version__,
        "zarr": zarr.__version__,
        "python": platform.python_version(),
        "input": str(args.store),
        "create_chopped_dataset": {
            "th_agent_prob": THRESHOLD,
            "num_frames_to_copy": FRAMES,
            "num_frames_gt": GT_FRAMES,
            "min_frame_future": MIN_FUTURE,
        },
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {target}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
