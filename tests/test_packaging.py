"""The explicit package list in pyproject.toml covers every sub-package (schemas/ is mapped in)."""

from __future__ import annotations

import tomllib

from tests.conftest import REPO


def test_every_subpackage_is_listed():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "lyftprep").rglob("__init__.py")}
    assert found - listed == set(), "add these to [tool.setuptools] packages"
    assert "lyftprep.schemas" in listed and config["package-dir"]["lyftprep.schemas"] == "schemas"


def test_schemas_importable():
    import lyftprep.schemas

    assert lyftprep.schemas.__file__.endswith("schemas/__init__.py")
