"""Every third-party module lyftprep imports is installed by ``pip install lyftprep`` (or ``lyftprep[torch]`` for
``lyftprep.torch``): the import graph, read with ``ast`` from the source, against pyproject.toml.

Each import (top level or inside a function: a lazy import fails just as late for a user) is mapped to its
distribution with ``importlib.metadata.packages_distributions()``; a requirement's extras (``dask[distributed]``)
count with what they pull in. The ``test`` extra never counts: CI installs it, users do not.
"""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib

from tests.conftest import REPO

TORCH_PACKAGE = "lyftprep.torch"  # the one sub-package that may use the `torch` extra


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement(spec: str) -> tuple[str, list[str]]:
    """(distribution, extras) of a PEP 508 string such as ``dask[distributed]>=2025.1``."""
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?", spec)
    assert m, spec
    return _norm(m.group(1)), [e.strip() for e in (m.group(2) or "").split(",") if e.strip()]


def _with_extras(specs: list[str]) -> set[str]:
    """The declared distributions, plus those each declared extra of theirs requires."""
    out: set[str] = set()
    for spec in specs:
        name, extras = _requirement(spec)
        out.add(name)
        for extra in extras:
            for req in md.requires(name) or []:
                if re.search(rf"extra\s*==\s*['\"]{re.escape(extra)}['\"]", req):
                    out.add(_requirement(req)[0])
    return out


def _declared() -> tuple[set[str], set[str]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    runtime = _with_extras(project["dependencies"])
    return runtime, runtime | _with_extras(project["optional-dependencies"]["torch"])


def _modules() -> dict[str, ast.Module]:
    out = {}
    for root, package in ((REPO / "lyftprep", "lyftprep"), (REPO / "schemas", "lyftprep.schemas")):
        for path in sorted(root.rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            out[name] = ast.parse(path.read_text(), str(path))
    return out


def _imports(tree: ast.Module) -> set[str]:
    """Absolute module names imported anywhere in ``tree``."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def _top_level_imports(tree: ast.Module) -> set[str]:
    """What importing the module runs: imports at module level (not in a function, not under TYPE_CHECKING)."""
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            continue
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        names |= _imports(ast.Module(body=[node], type_ignores=[]))
    return names


def _undeclared(runtime: set[str], with_torch: set[str]) -> list[str]:
    dists = md.packages_distributions()
    problems = []
    for module, tree in _modules().items():
        allowed = with_torch if module == TORCH_PACKAGE or module.startswith(TORCH_PACKAGE + ".") else runtime
        for name in sorted(_imports(tree)):
            top = name.split(".")[0]
            if top in sys.stdlib_module_names or top == "lyftprep":
                continue
            found = {_norm(d) for d in dists.get(top, [])}
            if not found:
                problems.append(f"{module} imports {name}: no installed distribution provides it")
            elif not found & allowed:
                extra = "[torch] " if allowed is with_torch else ""
                problems.append(f"{module} imports {name} ({', '.join(sorted(found))}), not a {extra}dependency")
    return problems


def test_every_import_is_a_declared_dependency():
    problems = _undeclared(*_declared())
    assert not problems, "declare these in pyproject.toml (or drop the import):\n" + "\n".join(problems)


def test_core_modules_do_not_import_torch_at_import_time():
    """`pip install lyftprep` (no torch) must import every module outside lyftprep.torch: only lazy imports of
    lyftprep.torch (inside the function that needs it) are allowed there."""
    modules = _modules()
    bad = [
        f"{module} imports {name} at module level"
        for module, tree in modules.items()
        if not module.startswith(TORCH_PACKAGE)
        for name in sorted(_top_level_imports(tree))
        if name == "torch" or name.startswith("torch.") or name.startswith(TORCH_PACKAGE)
    ]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_missing_declaration():
    """Not vacuous: without scipy declared, its import in the tracking scores is reported; torch is refused
    outside lyftprep.torch."""
    runtime, with_torch = _declared()
    problems = _undeclared(runtime - {"scipy"}, with_torch - {"scipy"})
    assert any(p.startswith("lyftprep.tracking.scoring imports scipy") for p in problems), problems
    problems = _undeclared(runtime, runtime)  # as if the torch extra were not declared
    assert any(p.startswith("lyftprep.torch.") and "imports torch" in p for p in problems), problems
    assert _requirement("dask[distributed]>=2025.1") == ("dask", ["distributed"])
    assert "distributed" in _with_extras(["dask[distributed]"])
