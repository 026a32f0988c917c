"""``lyftprep chop`` equals l5kit 1.5.0's create_chopped_dataset (tests/golden/l5kit_chop), and fails clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lyftprep.cli import main
from lyftprep.errors import StoreError
from lyftprep.evaluation import chop
from lyftprep.evaluation.csv import read_gt_csv
from lyftprep.features.selection import l5kit_agents_mask
from lyftprep.io import open_store
from lyftprep.io.format import ARRAY_DTYPES
from tests.evaluation.conftest import CHOP_GOLDEN, GOLDEN_SETS


def _all_rows(store, name: str) -> np.ndarray:
    return store._read(name, 0, store._arrays[name].shape[0])


def _check_equal_to_l5kit(result: chop.ChopResult, which: str) -> None:
    store_name, folder = GOLDEN_SETS[which]
    gold = CHOP_GOLDEN / which / folder
    ours, theirs = open_store(result.store), open_store(gold / store_name)
    for name in ARRAY_DTYPES:
        a, b = _all_rows(ours, name), _all_rows(theirs, name)
        assert a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), f"array {name} differs from l5kit's"
    assert ours.attrs == theirs.attrs
    mask, gold_mask = np.load(result.mask)["arr_0"], np.load(gold / "mask.npz")["arr_0"]
    assert mask.dtype == bool and mask.shape == gold_mask.shape
    assert np.array_equal(mask, gold_mask)
    assert result.n_masked == int(gold_mask.sum()) > 0
    gt, gold_gt = read_gt_csv(result.gt), read_gt_csv(gold / "gt.csv")
    assert np.array_equal(gt.timestamp, gold_gt.timestamp)
    assert np.array_equal(gt.track_id, gold_gt.track_id)
    assert np.array_equal(gt.avails, gold_gt.avails)
    assert gt.coords.shape == gold_gt.coords.shape == (result.n_masked, 50, 2)
    np.testing.assert_allclose(gt.coords, gold_gt.coords, rtol=0, atol=1e-4)
    assert (gt.coords[gt.avails == 0] == 0).all()
    # the header and the number layout are l5kit's too
    assert result.gt.read_text().splitlines()[0] == (gold / "gt.csv").read_text().splitlines()[0]


def test_real3_equals_l5kit(real3_chopped):
    _check_equal_to_l5kit(real3_chopped, "real3")
    assert real3_chopped.folder.name == "validate_chopped_100"  # l5kit's destination beside the store


def test_synth4_equals_l5kit(synth4_store: Path, tmp_path: Path):
    result = chop.chop_store(synth4_store, tmp_path / "chopped")
    assert result.folder == tmp_path / "chopped" and result.store == tmp_path / "chopped" / "scenes.zarr"
    _check_equal_to_l5kit(result, "synth4")


@pytest.mark.parametrize("which", ["real3", "synth4"])
def test_unchopped_agents_mask_equals_l5kit(which: str, request):
    """The mask is l5kit's agents mask of the unchopped store (the committed one), then the future rule."""
    store = open_store(request.getfixturevalue(f"{which}_store"))
    ours = np.concatenate([l5kit_agents_mask(store.read_scene(s)) for s in range(store.n_scenes)])
    assert np.array_equal(ours, np.load(CHOP_GOLDEN / which / "agents_mask.npz")["agents_mask"])


def test_cli_chop_and_its_errors(real3_store: Path, tmp_path: Path, capsys):
    out = tmp_path / "c"
    assert (
        main(
            [
                "chop",
                str(real3_store),
                "--frames",
                "100",
                "--gt-frames",
                "50",
                "--min-future",
                "10",
                "--threshold",
                "0.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "30 to predict" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["gt.csv", "mask.npz", "validate.zarr"]
    # an existing output is not replaced without --overwrite
    assert main(["chop", str(real3_store), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    # a scene with ≤ N frames: l5kit asserts "not enough frames"; lyftprep names the scene
    assert main(["chop", str(real3_store), "--frames", "248", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "scene 0" in err and "248 frames" in err and "array 'scenes'" in err
    assert not (tmp_path / "d").exists()
    assert main(["chop", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "e")]) == 2
    assert main(["chop", str(real3_store), "--frames", "0", "--out", str(tmp_path / "e")]) == 2


def test_short_scene_error_names_it(real_zarr: Path, tmp_path: Path):
    from lyftprep.synth.repeat import repeat_store

    short = Path(repeat_store(real_zarr, tmp_path / "short.zarr", 2, frames=120))
    with pytest.raises(StoreError, match=r"scene 0: has 120 frames; chopping at 120 .*\(2 of 2 scenes"):
        chop.chop_store(short, tmp_path / "x", frames=120)
    assert not (tmp_path / "x").exists()
    assert chop.chop_store(short, tmp_path / "y", frames=119).n_scenes == 2


def test_a_crash_leaves_no_chopped_set(real3_store: Path, tmp_path: Path, monkeypatch):
    def boom(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(chop, "write_gt_csv", boom)
    with pytest.raises(OSError, match="disk full"):
        chop.chop_store(real3_store, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its temporary sibling
