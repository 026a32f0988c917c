"""Fingerprints: a short hash of everything a stage's output depends on (inputs, parameters, versions)."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def digest(*parts: Any) -> str:
    """sha256 (first 24 hex digits) of the parts' canonical JSON."""
    blob = json.dumps(parts, sort_keys=True, default=_default, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__ if not k.startswith("_")}
    if isinstance(obj, set | frozenset):
        return sorted(obj)
    raise TypeError(f"cannot fingerprint {type(obj).__name__}")
