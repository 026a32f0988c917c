"""Every sample equal to the layout before the compact cache (issue 24): every key, form and noise setting.

The references (``reference/*.json``, made by ``make_reference_samples.py`` with the code before the layout
changed) hold, per setting, form and key, a sha256 over the dtype, shape and bytes of that key in every sample;
here the same catalogs are built with the current code and hashed the same way.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import REAL_ZARR, SHARED
from tests.shards import make_reference_samples as ref

REFERENCE = Path(__file__).resolve().parent / "reference"


def _compare(kind: str, tmp_path: Path) -> None:
    expected = json.loads((REFERENCE / f"{kind}.json").read_text())
    got = ref.sample_digests(ref.build(kind, tmp_path, SHARED))
    assert sorted(got) == sorted(expected), "the catalog's noise settings changed: regenerate the references"
    bad = [
        f"{setting} / {form} / {key}"
        for setting, forms in expected.items()
        for form, keys in forms.items()
        for key in sorted(set(keys) | set(got[setting][form]))
        if got[setting][form].get(key) != keys.get(key)
    ]
    assert not bad, f"{len(bad)} (setting / form / key) differ from the reference layout: {bad[:20]}"


def test_synthetic_samples_equal_the_reference_layout(tmp_path):
    _compare("sample", tmp_path)


def test_real_scene_samples_equal_the_reference_layout(tmp_path):
    if not REAL_ZARR.is_dir():
        pytest.skip(f"the real Lyft sample is not here ({REAL_ZARR}); it lives in the workplace's ../shared")
    _compare("real", tmp_path)
