"""Shared helpers of lyftprep's benchmark scripts (see ``benchmarks/README.md``).

Importing this package pins the numeric libraries to one thread *before* numpy, OpenCV or torch are imported,
so every script that imports it first measures one core, as the issues' targets are stated.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import datetime  # noqa: E402
import importlib.metadata  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
from collections.abc import Iterable  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DIR = REPO.parent / "shared" / "data" / "lyft-sample"
DEFAULT_L5KIT_VENV = Path.home() / ".cache" / "lyftprep" / "l5kit-venv"
# Versions worth recording next to a number (the ones whose speed the benchmarks depend on).
KEY_PACKAGES = (
    "numpy",
    "zarr",
    "numcodecs",
    "opencv-python-headless",
    "pyarrow",
    "polars",
    "dask",
    "distributed",
    "torch",
    "protobuf",
    "psutil",
)


def l5kit_venv_candidates() -> list[Path]:
    """Where the l5kit 1.5.0 reference venv is looked for, in order: ``$L5KIT_VENV``, ``/root/l5kit-venv``,
    then ``benchmarks/l5kit_venv.sh``'s default (``~/.cache/lyftprep/l5kit-venv``)."""
    out = []
    if os.environ.get("L5KIT_VENV"):
        out.append(Path(os.environ["L5KIT_VENV"]).expanduser())
    out += [Path("/root/l5kit-venv"), DEFAULT_L5KIT_VENV]
    return out


def find_l5kit_python() -> Path | None:
    """The l5kit venv's python, or None (l5kit rows are then skipped, saying so)."""
    for venv in l5kit_venv_candidates():
        py = venv / "bin" / "python"
        if py.is_file() and os.access(py, os.X_OK):
            return py
    return None


def l5kit_missing_message() -> str:
    tried = ", ".join(str(v) for v in l5kit_venv_candidates())
    return (
        f"l5kit rows skipped: no l5kit venv found (looked in {tried}); "
        "create one with benchmarks/l5kit_venv.sh or set L5KIT_VENV"
    )


def median(values: Iterable[float]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return statistics.median(vals) if vals else None


def ratio(numerator: float | None, denominator: float | None) -> float | None:
    if numerator is None or denominator is None or denominator <= 0:
        return None
    return numerator / denominator


def tree_bytes(path: str | os.PathLike[str]) -> int:
    """Bytes of every regular file under ``path`` (0 when absent)."""
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for f in files:
            p = os.path.join(dirpath, f)
            if os.path.isfile(p) and not os.path.islink(p):
                total += os.path.getsize(p)
    return total


def zarr_v2_chunk_bytes(path: str | os.PathLike[str]) -> int:
    """The raw data of an l5kit zarr v2 store: its chunk files, without the ``.zarray``/``.zattrs`` metadata."""
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files if not f.startswith("."))
    return total


def package_versions(names: Iterable[str] = KEY_PACKAGES) -> dict[str, str]:
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _ram_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _os_name() -> str:
    try:
        for line in Path("/etc/os-release").read_text().splitlines():
            if line.startswith("PRETTY_NAME="):
                return f"{line.split('=', 1)[1].strip().strip(chr(34))} (kernel {platform.release()})"
    except OSError:
        pass
    return platform.platform()


def machine_info() -> dict:
    """The machine a benchmark ran on: CPU, cores, RAM, OS, Python, load, key package versions, date."""
    try:
        cores_usable = len(os.sched_getaffinity(0))
    except AttributeError:
        cores_usable = os.cpu_count()
    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cores_usable": cores_usable,
        "ram_bytes": _ram_bytes(),
        "os": _os_name(),
        "python": platform.python_version(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "packages": package_versions(),
        "threads_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
    }
