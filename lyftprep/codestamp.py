"""What a stage's output bytes depend on besides its inputs and parameters: lyftprep's code and the libraries'.

A stage's fingerprint (:mod:`lyftprep.pipeline.dag`, the map raster's in :mod:`lyftprep.maps.raster`) carries
:func:`code_stamp`, so an edited rasteriser or an upgraded OpenCV rebuilds the outputs they make instead of
serving yesterday's as today's (schemas/README.md, "Fingerprints"):

* **lyftprep's code**: the sha256 of the syntax trees (``ast.dump``, docstrings dropped: comments, formatting and
  docs change nothing) of every lyftprep module the stage's writers import, transitively, lazy imports included.
  No number to remember to bump; an edit of code a stage never imports leaves its outputs alone.
* **the libraries** that produce the bytes, each to the precision at which a release can change them: the
  full version of a writer that stamps or encodes the bytes itself (the Parquet writers put their version in
  every footer; numcodecs and python-zstandard bundle their own zstd; zarr writes the metadata JSON; OpenCV's
  line drawing and anti-aliasing change between releases), NumPy's major.minor (its feature releases change
  SIMD kernels and may change ``Generator`` streams; its patch releases fix bugs only).

The module also builds lyftprep's module import graph (``tests/test_import_graph.py`` asserts it is acyclic).
It imports nothing of lyftprep, so every layer can use it.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "lyftprep"
ROOT = Path(__file__).resolve().parent


@dataclass(frozen=True)
class StageCode:
    """The code behind a stage's bytes: the modules that write them and the libraries they call."""

    modules: tuple[str, ...]  # entry modules; every lyftprep module they import counts too
    libraries: tuple[tuple[str, int | None], ...]  # (import name, version parts kept; None: the full version)


_PARQUET = (("polars", None), ("pyarrow", None))
_ZARR = (("zarr", None), ("numcodecs", None), ("zstandard", None))
_NUMPY = (("numpy", 2),)
_OPENCV = (("cv2", None),)

STAGE_CODE: dict[str, StageCode] = {
    "tracks": StageCode(("lyftprep.pipeline.stages", "lyftprep.tracking.settings"), _NUMPY + _PARQUET),
    "static": StageCode(("lyftprep.pipeline.stages", "lyftprep.shards.features"), _NUMPY + _PARQUET + _ZARR + _OPENCV),
    "identity": StageCode(("lyftprep.pipeline.stages", "lyftprep.shards.features"), _NUMPY + _PARQUET + _ZARR),
    "index": StageCode(("lyftprep.pipeline.index",), _NUMPY + _PARQUET),
    "noise_index": StageCode(("lyftprep.pipeline.index",), _NUMPY + _PARQUET),
    "map_raster": StageCode(("lyftprep.maps.raster",), _NUMPY + _ZARR + _OPENCV),
}  # fmt: skip


# ---- the import graph -----------------------------------------------------------------------------------------
@functools.cache
def module_files(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """{dotted module name: its file} of every module of the package (a package is its ``__init__``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join((package, *parts))] = path
    return out


@functools.cache
def _known() -> frozenset[str]:
    return frozenset(module_files())


def _resolve(node: ast.Import | ast.ImportFrom, here: str, is_package: bool, known: frozenset[str]) -> set[str]:
    """The package's modules an import statement imports (``from a import b`` is ``a.b`` when that is a module)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
        return {_known_prefix(n, known) for n in names} - {None}  # type: ignore[operator]
    base = node.module or ""
    if node.level:
        anchor = here.split(".") if is_package else here.split(".")[:-1]
        anchor = anchor[: len(anchor) - (node.level - 1)]
        base = ".".join([*anchor, base] if base else anchor)
    found = set()
    for a in node.names:
        sub = f"{base}.{a.name}"
        hit = sub if sub in known else _known_prefix(base, known)
        if hit is not None:
            found.add(hit)
    return found


def _known_prefix(name: str, known: frozenset[str]) -> str | None:
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in known:
            return ".".join(parts[:n])
    return None


def _top_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Imports run when the module is imported: module-level statements, inside ``if``/``try`` blocks too
    (``if TYPE_CHECKING:`` included: a type checker follows it), not inside functions or classes."""
    out: list[ast.Import | ast.ImportFrom] = []
    todo: list[ast.stmt] = list(tree.body)
    while todo:
        stmt = todo.pop(0)
        if isinstance(stmt, ast.Import | ast.ImportFrom):
            out.append(stmt)
        elif isinstance(stmt, ast.If | ast.Try | ast.With):
            for block in ("body", "orelse", "finalbody", "handlers"):
                for s in getattr(stmt, block, []):
                    todo.extend(s.body if isinstance(s, ast.ExceptHandler) else [s])
    return out


@functools.cache
def imports_of(name: str, top_level_only: bool = True) -> frozenset[str]:
    """The package's modules that module ``name`` imports: at module level only, or every import (lazy ones too)."""
    files = module_files()
    path = files[name]
    tree = _parse(path)
    nodes = _top_level_imports(tree) if top_level_only else [
        n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)
    ]  # fmt: skip
    deps: set[str] = set()
    for node in nodes:
        deps |= _resolve(node, name, path.name == "__init__.py", _known())
    return frozenset(deps - {name})


def import_graph(top_level_only: bool = True) -> dict[str, frozenset[str]]:
    """{module: the package's modules it imports} for every module of the package."""
    return {name: imports_of(name, top_level_only) for name in module_files()}


def find_cycle(graph: dict[str, frozenset[str]]) -> list[str] | None:
    """One import cycle ``[a, b, …, a]``, or None when the graph is acyclic (a depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return [*path[path.index(dep) :], dep]
            if dep not in state and (cycle := visit(dep)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def closure(modules: tuple[str, ...]) -> list[str]:
    """The modules and every package module they import, transitively, lazy imports included."""
    seen: set[str] = set()
    todo = list(modules)
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(imports_of(m, top_level_only=False))  # parsed on demand: only what the stage reaches
    return sorted(seen)


# ---- the stamp --------------------------------------------------------------------------------------------------
@functools.cache
def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), str(path))


def tree_text(source: str) -> str:
    """Python source as its syntax tree without docstrings, as text: what a code edit must change to count
    (comments, formatting and docstrings do not)."""
    return _dump_without_docstrings(ast.parse(source))


def _dump_without_docstrings(tree: ast.Module) -> str:
    """``ast.dump`` of ``tree`` once its docstrings are dropped (in place: imports, all the graph reads, stay)."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


@functools.cache
def module_text(name: str) -> str:
    """:func:`tree_text` of a module of the package (from the tree its imports were read from: parsed once)."""
    return _dump_without_docstrings(_parse(module_files()[name]))


@functools.cache
def code_digest(modules: tuple[str, ...]) -> str:
    """sha256 over the docstring-free syntax trees of ``modules`` and all they import (24 hex digits)."""
    h = hashlib.sha256()
    for name in closure(modules):
        h.update(name.encode() + b"\0" + module_text(name).encode() + b"\0")
    return h.hexdigest()[:24]


@functools.cache
def library_version(module: str) -> str:
    """The installed version of a library (its ``__version__``)."""
    return str(importlib.import_module(module).__version__)


def _kept(version: str, parts: int | None) -> str:
    return version if parts is None else ".".join(version.split(".")[:parts])


def code_stamp(stage: str) -> dict:
    """What ``stage``'s bytes depend on beyond its inputs: ``{"code": digest, "libraries": {name: version}}``."""
    spec = STAGE_CODE[stage]
    return {
        "code": code_digest(spec.modules),
        "libraries": {name: _kept(library_version(name), parts) for name, parts in spec.libraries},
    }
