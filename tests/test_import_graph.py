"""No import circle in lyftprep (issue 23): the module import graph, built from the sources with ``ast`` at module
granularity and counting the imports a module runs when it is imported (``if TYPE_CHECKING:`` included), is
acyclic."""

from __future__ import annotations

from lyftprep import codestamp


def test_the_graph_is_read_from_the_sources():
    graph = codestamp.import_graph(top_level_only=True)
    assert set(graph) == set(codestamp.module_files()) and len(graph) > 50
    assert "lyftprep.cache.fs" in graph["lyftprep.cache.storage"]  # from lyftprep.cache.fs import CacheFS
    assert "lyftprep.cache.layout" in graph["lyftprep.cache.manifest"]  # from lyftprep.cache import layout
    assert "lyftprep.cache.remote" not in graph["lyftprep.cache.storage"]  # imported inside a function only
    assert "lyftprep.cache.remote" in codestamp.import_graph(top_level_only=False)["lyftprep.cache.storage"]


def test_no_module_imports_itself_through_others():
    cycle = codestamp.find_cycle(codestamp.import_graph(top_level_only=True))
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


def test_a_circle_is_found():
    graph = {"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a"}), "d": frozenset({"a"})}
    assert codestamp.find_cycle(graph) == ["a", "b", "c", "a"]
    assert codestamp.find_cycle({"a": frozenset({"b"}), "b": frozenset()}) is None
