"""fsspec storage options (credentials, endpoint) that are held in memory and never shown or written.

They come from ``catalog.yaml``'s ``storage_options`` (or ``Catalog.open(storage_options=...)``) and travel with
the build's jobs to the Dask workers; nothing writes them to the cache (BUILD.json, manifests, index.json,
ledger) or to a log: ``repr`` and ``str`` name the keys only, and the object is not JSON-serialisable, so a
stray ``json.dumps`` fails instead of leaking a secret.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any


class StorageOptions(Mapping[str, Any]):
    """A read-only mapping of fsspec keyword arguments whose values are never printed."""

    def __init__(self, options: Mapping[str, Any] | None = None) -> None:
        self._options = dict(options or {})

    def __getitem__(self, key: str) -> Any:
        return self._options[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._options)

    def __len__(self) -> int:
        return len(self._options)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._options)))

    def __repr__(self) -> str:
        keys = ", ".join(sorted(self._options))
        return f"StorageOptions({keys}{': values hidden' if keys else ''})"

    __str__ = __repr__

    def __reduce__(self):
        return (StorageOptions, (self._options,))

    def as_kwargs(self) -> dict[str, Any]:
        """A fresh dict to pass as ``**kwargs`` to fsspec."""
        return dict(self._options)
