"""Noise setting names, fingerprints and the stage function's dispatch."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.errors import CatalogError
from lyftprep.tracking import NoiseSetting, assign_identities, study_modes, study_noise_settings, study_sweep
from lyftprep.tracking.settings import format_p, idswitch_name
from tests.factories import make_scene


@pytest.mark.parametrize(
    ("name", "kind", "p", "mode", "preset"),
    [
        ("none", "none", 0.0, None, None),
        ("idswitch-p0.02-N", "idswitch", 0.02, "N", None),
        ("idswitch-p0.01-1", "idswitch", 0.01, "1", None),
        ("idswitch-p0.2-2", "idswitch", 0.2, "2", None),
        ("idswitch-p0-1", "idswitch", 0.0, "1", None),
        ("idswitch-p1-N", "idswitch", 1.0, "N", None),
        ("tracker-lyft-10hz", "tracker", 0.0, None, "lyft-10hz"),
        ("tracker-nuscenes-verbatim", "tracker", 0.0, None, "nuscenes-verbatim"),
    ],
)
def test_parse_known_names(name, kind, p, mode, preset):
    s = NoiseSetting.parse(name, seed=3)
    assert (s.name, s.kind, s.p, s.mode, s.preset, s.seed) == (name, kind, p, mode, preset, 3)
    assert s.radius_m == 5.0


@pytest.mark.parametrize(
    "name",
    ["", "None", "idswitch", "idswitch-p0.02", "idswitch-p0.02-3", "idswitch-0.02-N", "idswitch-p-0.1-N",
     "idswitch-p1.5-N", "idswitch-p0.02-n", "idswitch-p.5-N", "tracker-", "tracker-kitti", "tracker-lyft-10hz-x",
     " none"],
)  # fmt: skip
def test_bad_names_raise_catalog_error_naming_the_setting(name):
    with pytest.raises(CatalogError) as err:
        NoiseSetting.parse(name)
    assert repr(name) in err.value.where


def test_overrides_and_bad_fields():
    s = NoiseSetting.parse("idswitch-p0.02-N", radius_m=3.0)
    assert s.radius_m == 3.0
    with pytest.raises(CatalogError, match="unknown field"):
        NoiseSetting.parse("idswitch-p0.02-N", p=0.5)
    with pytest.raises(CatalogError, match="radius_m"):
        NoiseSetting.parse("idswitch-p0.02-N", radius_m=0.0)
    with pytest.raises(CatalogError, match="seed"):
        NoiseSetting.parse("none", seed=-1)


def test_fingerprint_covers_everything_that_changes_the_output():
    base = NoiseSetting.parse("idswitch-p0.02-N")
    assert base.fingerprint() == NoiseSetting.parse("idswitch-p0.02-N").fingerprint()
    # The same parameters written differently are the same setting.
    assert base.fingerprint() == NoiseSetting.parse("idswitch-p0.020-N").fingerprint()
    others = [
        NoiseSetting.parse("idswitch-p0.03-N"),
        NoiseSetting.parse("idswitch-p0.02-2"),
        NoiseSetting.parse("idswitch-p0.02-N", seed=1),
        NoiseSetting.parse("idswitch-p0.02-N", radius_m=4.0),
        NoiseSetting.parse("idswitch-p0.02-N", label_threshold=0.4),
    ]
    prints = {base.fingerprint(), *(o.fingerprint() for o in others)}
    assert len(prints) == 1 + len(others)
    trackers = {NoiseSetting.parse(f"tracker-{p}").fingerprint() for p in ("lyft-10hz", "nuscenes-verbatim")}
    assert len(trackers) == 2
    assert NoiseSetting.parse("none").fingerprint() == NoiseSetting.parse("none", seed=5).fingerprint()


def test_p_formatting_round_trips():
    for p in (0.0, 0.002, 0.005, 0.008, 0.01, 0.02, 0.05, 0.1, 0.2, 1e-5, 1.0):
        name = idswitch_name(p, "N")
        assert "e" not in format_p(p)
        assert NoiseSetting.parse(name).p == p


def test_study_sweep_names_parse_and_cover_the_paper():
    sweep = study_sweep()
    ps = [NoiseSetting.parse(n).p for n in sweep]
    assert ps[0] == 0.0 and ps[-1] == 0.2 and 0.008 in ps and 0.01 in ps and 0.02 in ps
    assert ps == sorted(ps)
    assert {NoiseSetting.parse(n).mode for n in sweep} == {"1"}
    modes = study_modes()
    assert [NoiseSetting.parse(n).mode for n in modes] == ["1", "2", "N"]
    assert {NoiseSetting.parse(n).p for n in modes} == {0.01}
    every = study_noise_settings()
    assert every[0] == "none" and "tracker-lyft-10hz" in every and "tracker-nuscenes-verbatim" in every
    assert len(every) == len(set(every))
    assert set(sweep) | set(modes) <= set(every)


def test_none_is_the_dataset_identities_all_confirmed():
    scene = make_scene(n_tracks=5, drop_prob=0.2)
    ident = assign_identities(scene, NoiseSetting.parse("none"))
    np.testing.assert_array_equal(ident.track_id, scene.track_id)
    assert ident.track_id is not scene.track_id
    assert ident.confirmed.dtype == bool and ident.confirmed.all()


def test_dispatch_shapes():
    scene = make_scene(n_tracks=5, drop_prob=0.2)
    for name in ("idswitch-p0.5-N", "tracker-lyft-10hz", "tracker-nuscenes-verbatim"):
        ident = assign_identities(scene, NoiseSetting.parse(name))
        assert ident.track_id.shape == (scene.n_agents,) and ident.track_id.dtype == np.int64
        assert ident.confirmed.shape == (scene.n_agents,) and ident.confirmed.dtype == bool
        assert isinstance(ident.stats, dict)
