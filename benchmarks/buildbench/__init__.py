"""The parts of ``benchmarks/bench_build.py``, each owning one measurement (see its docstring)."""
