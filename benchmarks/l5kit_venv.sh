#!/usr/bin/env bash
# Create (idempotently) the l5kit 1.5.0 reference venv used by benchmarks/l5kit_baseline.py and
# tests/golden/make_l5kit_golden.py. It is never a dependency of lyftprep itself.
#
#   benchmarks/l5kit_venv.sh                 # venv at ${L5KIT_VENV:-$HOME/.cache/lyftprep/l5kit-venv}
#   L5KIT_VENV=/some/dir benchmarks/l5kit_venv.sh
#   PYTHON=python3.11 benchmarks/l5kit_venv.sh
#
# Recipe (../shared/l5kit-baseline/README.md): CPU torch 2.13.0 first, then l5kit 1.5.0 without its
# dependencies (its metadata pins numpy~=1.19, torch<2, Python 3.7/3.8), then the tested runtime pins.
# pip's "l5kit requires ..." warnings are expected. Scripts using this venv must set
# np.int = int, np.bool = bool, np.float = float before importing l5kit.
# Prints the venv's python path on the last line of stdout.
set -euo pipefail

VENV="${L5KIT_VENV:-$HOME/.cache/lyftprep/l5kit-venv}"
PY="${PYTHON:-python3}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REQ="${L5KIT_REQUIREMENTS:-$HERE/../../shared/l5kit-baseline/requirements.txt}"

check() {
    [ -x "$VENV/bin/python" ] || return 1
    "$VENV/bin/python" - <<'EOF' >/dev/null 2>&1
import importlib.metadata as md
want = {"l5kit": "1.5.0", "torch": "2.13.0", "numpy": "1.26.4", "zarr": "2.18.7",
        "opencv-python-headless": "4.10.0.84"}
for name, ver in want.items():
    got = md.version(name)
    assert got == ver or got.startswith(ver + "+"), (name, got)
import numpy as np
np.int = int; np.bool = bool; np.float = float
import l5kit.dataset, l5kit.rasterization  # noqa: F401
EOF
}

if check; then
    echo "l5kit venv already complete: $VENV" >&2
    echo "$VENV/bin/python"
    exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
    mkdir -p "$(dirname "$VENV")"
    "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/pip" install --disable-pip-version-check)

"${PIP[@]}" torch==2.13.0                 # the CPU build; never install a CUDA one here
"${PIP[@]}" --no-deps l5kit==1.5.0
if [ -f "$REQ" ]; then
    "${PIP[@]}" -r "$REQ"
else
    # Same pins as ../shared/l5kit-baseline/requirements.txt, for checkouts without ../shared.
    echo "note: $REQ not found; using the built-in pins" >&2
    "${PIP[@]}" numpy==1.26.4 opencv-python-headless==4.10.0.84 protobuf==3.20.3 zarr==2.18.7 \
        numcodecs==0.15.2 pymap3d==3.2.0 scipy==1.17.1 transforms3d==0.4.2 PyYAML==6.0.4 tqdm==4.70.1 \
        prettytable==3.19.0 shapely==2.2.0 imageio==2.38.2
fi

if ! check; then
    echo "error: $VENV was built but l5kit 1.5.0 does not import with the expected versions" >&2
    exit 1
fi
echo "$VENV/bin/python"
