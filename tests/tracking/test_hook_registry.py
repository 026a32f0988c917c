"""User-defined noise registered by name: the catalog's ``noise_hooks:`` and the ``lyftprep.noise`` entry point
group; a composition using one fingerprints its name, parameters and declared version."""

from __future__ import annotations

from importlib import metadata

import numpy as np
import pytest

import tests.tracking.noise_hooks as hooks
from lyftprep.errors import CatalogError
from lyftprep.pipeline.config import load_catalog
from lyftprep.tracking.composition import Composition, run_composition
from tests.tracking.conftest import mixed_scene

CATALOG = """\
version: 1
sources:
  s: {synthetic: {scenes: 1, seed: 0, frames: 30}}
noise_hooks:
  shift: tests.tracking.noise_hooks:shift_east
"""


@pytest.fixture
def entry_points(monkeypatch):
    """A fake installed package registering ``every_other`` (and ``shift``, which the catalog overrides)."""
    eps = [
        metadata.EntryPoint("every_other", "tests.tracking.noise_hooks:every_other_frame", "lyftprep.noise"),
        metadata.EntryPoint("shift", "tests.tracking.noise_hooks:every_other_frame", "lyftprep.noise"),
        metadata.EntryPoint("other", "elsewhere:fn", "another.group"),
    ]

    def fake(**kw):
        return metadata.EntryPoints(ep for ep in eps if ep.group == kw.get("group"))

    monkeypatch.setattr(metadata, "entry_points", fake)


def _catalog(tmp_path, text=CATALOG):
    path = tmp_path / "catalog.yaml"
    path.write_text(text)
    return load_catalog(path)


def test_catalog_hook_runs_as_its_module_function_and_fingerprints_its_name(tmp_path):
    cfg = _catalog(tmp_path)
    assert cfg.noise_hooks == {"shift": "tests.tracking.noise_hooks:shift_east"}
    scene = mixed_scene(3, n_frames=20, n_tracks=10)
    named = Composition.parse("hook(shift,metres=2)+tracker-lyft-10hz", hooks=cfg.noise_hooks)
    inline = Composition.parse("hook(tests.tracking.noise_hooks:shift_east,metres=2)+tracker-lyft-10hz")
    (d1, i1), (d2, i2) = run_composition(scene, named), run_composition(scene, inline)
    np.testing.assert_array_equal(d1.scene.centroid_m, d2.scene.centroid_m)
    np.testing.assert_array_equal(i1.track_id, i2.track_id)
    fp = named.fingerprint()
    assert "hook:tests.tracking.noise_hooks:shift_east/name=shift/v2/metres=2" in fp and fp != inline.fingerprint()
    other = Composition.parse("hook(shift,metres=3)+tracker-lyft-10hz", hooks=cfg.noise_hooks)
    assert other.fingerprint() != fp  # the parameters
    with pytest.raises(CatalogError, match=r"no noise hook is registered as 'shift'.*noise_hooks"):
        Composition.parse("hook(shift,metres=2)")  # without the catalog's mapping, the name is unknown


def test_the_declared_version_is_in_the_fingerprint(tmp_path, monkeypatch):
    cfg = _catalog(tmp_path)
    before = Composition.parse("hook(shift)", hooks=cfg.noise_hooks).fingerprint()
    monkeypatch.setattr(hooks.shift_east, "noise_version", "3")
    after = Composition.parse("hook(shift)", hooks=cfg.noise_hooks).fingerprint()
    assert "/v2/" in before and "/v3/" in after


def test_entry_point_hooks_and_the_catalog_wins_a_shared_name(tmp_path, entry_points):
    scene = mixed_scene(4, n_frames=20, n_tracks=10)
    comp = Composition.parse("hook(every_other)")
    assert comp.parts[0].family == "hook:tests.tracking.noise_hooks:every_other_frame"
    assert "name=every_other/v1" in comp.fingerprint()
    det, _ = run_composition(scene, comp)
    assert np.all(det.scene.agent_frame % 2 == 0) and det.scene.n_agents > 0
    # a name both declare: the catalog's
    cfg = _catalog(tmp_path)
    assert Composition.parse("hook(shift)", hooks=cfg.noise_hooks).parts[0].family.endswith(":shift_east")
    assert Composition.parse("hook(shift)").parts[0].family.endswith(":every_other_frame")
    with pytest.raises(CatalogError, match=r"registered: every_other, shift"):
        Composition.parse("hook(nothing)")


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ("bad: tests.tracking.noise_hooks:undeclared", r"noise_hooks\.bad.*noise_hook\(version"),
        ("bad: tests.tracking.noise_hooks", r"noise_hooks\.bad.*module:function"),
        ("bad: tests.tracking.no_such_module:fn", r"noise_hooks\.bad.*cannot load"),
        ("2bad: tests.tracking.noise_hooks:shift_east", r"noise_hooks\.2bad.*identifier"),
    ],
)
def test_bad_catalog_hooks_are_named(tmp_path, entry, message):
    text = CATALOG.replace("  shift: tests.tracking.noise_hooks:shift_east", "  " + entry)
    with pytest.raises(CatalogError, match=message):
        _catalog(tmp_path, text)
