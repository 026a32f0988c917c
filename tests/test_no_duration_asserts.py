"""No test asserts a wall or CPU time: on a loaded machine such a test fails for no fault of the code (timings
belong in ``benchmarks/``). A time read may still bound a wait (a deadline that raises), never an ``assert``."""

from __future__ import annotations

import ast
from pathlib import Path

CLOCKS = {"perf_counter", "perf_counter_ns", "time", "time_ns", "monotonic", "monotonic_ns", "process_time"}
TESTS = Path(__file__).resolve().parent


def _reads_clock(node: ast.AST) -> bool:
    return any(
        isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in CLOCKS for n in ast.walk(node)
    )


def _names(node: ast.AST) -> set[str]:
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}


def duration_asserts(source: str) -> list[int]:
    """Line numbers of ``assert`` statements that use a clock read, directly or through assigned names."""
    tree = ast.parse(source)
    timed: set[str] = set()
    for node in ast.walk(tree):  # names holding clock reads, and names computed from them
        if isinstance(node, ast.Assign) and (_reads_clock(node.value) or _names(node.value) & timed):
            timed |= {n for t in node.targets for n in _names(t)}
    return [
        n.lineno
        for n in ast.walk(tree)
        if isinstance(n, ast.Assert) and (_reads_clock(n.test) or _names(n.test) & timed)
    ]


def test_the_detector_finds_both_forms():
    direct = "import time\ndef test():\n    t0 = time.perf_counter()\n    assert time.perf_counter() - t0 < 60\n"
    derived = "def test():\n    t0 = time.monotonic()\n    dt = (time.monotonic() - t0) / 3\n    assert dt < 0.5\n"
    deadline = "def f():\n    end = time.monotonic() + 60\n    if time.monotonic() > end:\n        raise RuntimeError\n"
    assert duration_asserts(direct) == [4] and duration_asserts(derived) == [4] and duration_asserts(deadline) == []


def test_no_test_asserts_a_duration():
    found = {
        f"{path.relative_to(TESTS)}:{line}"
        for path in sorted(TESTS.rglob("*.py"))
        if path.name != Path(__file__).name
        for line in duration_asserts(path.read_text())
    }
    assert not found, f"tests asserting a duration (move the timing to benchmarks/): {sorted(found)}"
