"""``lyftprep init`` on a folder laid out like the Lyft prediction download, then ``build --source``.

The fixture: the real sample scene repeated (``repeat_store``) as scenes/{sample,train,train_full,validate}.zarr;
l5kit 1.5.0's own ``create_chopped_dataset`` output of the real scene ×3 (tests/golden/l5kit_chop/real3) as
scenes/validate_chopped_100/, and that chopped store with its mask as scenes/test.zarr + scenes/mask.npz; the
synthetic map A as semantic_map/semantic_map.pb; an aerial_map/ folder; and a store of a name the download
does not have (listed, never made a source).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from lyftprep.cli import main
from tests.conftest import GOLDEN

CHOPPED = GOLDEN / "l5kit_chop" / "real3" / "validate_chopped_100"


def _run(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture(scope="module")
def download(tmp_path_factory, real_sample_dir: Path) -> Path:
    from lyftprep.synth.repeat import repeat_store

    root = tmp_path_factory.mktemp("lyft")
    scenes = root / "scenes"
    for stem, n in (("sample", 2), ("train", 3), ("train_full", 4), ("validate", 2)):
        repeat_store(real_sample_dir / "single_scene.zarr", scenes / f"{stem}.zarr", n)
    shutil.copytree(CHOPPED, scenes / "validate_chopped_100")
    shutil.copytree(CHOPPED / "validate.zarr", scenes / "test.zarr")
    shutil.copyfile(CHOPPED / "mask.npz", scenes / "mask.npz")
    shutil.copytree(CHOPPED / "validate.zarr", scenes / "my_subset.zarr")  # not a name of the download
    (root / "semantic_map").mkdir()
    shutil.copyfile(real_sample_dir / "maps" / "map_a.pb", root / "semantic_map" / "semantic_map.pb")
    shutil.copyfile(real_sample_dir / "meta.json", root / "meta.json")
    (root / "aerial_map").mkdir()
    shutil.copyfile(real_sample_dir / "aerial_map.png", root / "aerial_map" / "aerial_map.png")
    return root


def test_init_names_every_store_of_the_download(download, tmp_path, capsys):
    out = tmp_path / "lyft.yaml"
    code, text = _run(capsys, "init", download, "--out", out)
    assert code == 0, text
    doc = yaml.safe_load(out.read_text())
    src = doc["sources"]
    scenes = download / "scenes"
    assert set(src) == {"sample", "train", "train_full", "validate", "validate_chopped_100", "test"}
    # the full validation store keeps its name; the chopped one never replaces it
    assert src["validate"]["store"] == str(scenes / "validate.zarr")
    assert src["validate"]["split"] == "validation" and "mask" not in src["validate"]
    chopped = src["validate_chopped_100"]
    assert chopped["store"] == str(scenes / "validate_chopped_100" / "validate.zarr")
    assert chopped["mask"] == str(scenes / "validate_chopped_100" / "mask.npz")
    assert chopped["ground_truth"] == str(scenes / "validate_chopped_100" / "gt.csv")
    assert chopped["split"] == "validation"
    assert src["test"]["mask"] == str(scenes / "mask.npz") and src["test"]["split"] == "test"
    assert "ground_truth" not in src["test"]
    assert all(s["map"].endswith("semantic_map/semantic_map.pb") for s in src.values())
    # packed shards, never one shard per scene
    assert doc["shards"] == {"samples_per_shard": 2048}
    # the giant store is opt-in, and said so
    assert doc["default_sources"] == ["sample", "test", "train", "validate", "validate_chopped_100"]
    assert "train_full only when named: --source NAME" in text
    # what it found, what it left alone, what each build would cost
    assert f"not recognised (no source made): {scenes / 'my_subset.zarr'}" in text
    assert "aerial_map" in text and "not used" in text
    for name in src:
        row = next(line for line in text.splitlines() if line.split()[:1] == [name])
        scenes_n, samples, _size, _unit, cpu_h, files = row.split()[1:7]
        assert int(scenes_n) >= 1 and int(samples) > 0 and float(cpu_h) > 0 and int(files) > 0, row
    full = next(line for line in text.splitlines() if line.split()[:1] == ["train_full"])
    assert full.split()[1] == "4" and full.endswith("--source train_full only")
    total = next(line for line in text.splitlines() if line.strip().startswith("(plain build)"))
    assert total.split()[2] == "13", total  # every source but train_full: 2 + 3 + 3 (chopped) + 2 + 3 (test)


def _small_catalog(capsys, download: Path, tmp_path: Path, settings: list[str]) -> tuple[Path, Path]:
    """``init``'s catalog of the download with features small enough to build in seconds."""
    out, cache = tmp_path / "lyft.yaml", tmp_path / "cache"
    assert _run(capsys, "init", download, "--out", out, "--cache", cache)[0] == 0
    doc = yaml.safe_load(out.read_text())
    doc["features"].update(
        raster_size_px=[64, 64], pixel_size_m=1.0, output_grid=16, history_steps=3, future_steps=10, frame_stride=60
    )
    doc["noise"]["settings"] = settings
    out.write_text(yaml.safe_dump(doc))
    return out, cache


def test_build_builds_only_the_named_sources(download, tmp_path, capsys):
    out, cache = _small_catalog(capsys, download, tmp_path, ["none", "idswitch-p0.2-2"])
    code, text = _run(capsys, "build", "--catalog", out, "--source", "train", "--source", "validate",
                      "--workers", "0", "--no-progress")  # fmt: skip
    assert code == 0, text
    assert "not built: sample, test, train_full, validate_chopped_100" in text
    assert sorted(p.name for p in (cache / "sources").iterdir()) == ["train", "validate"]
    code, text = _run(capsys, "catalog", "--catalog", out, "ls", "--format", "csv")
    assert code == 0 and "--source train_full" in text, text  # what builds an opt-in source names it
    code, text = _run(capsys, "catalog", "--catalog", out, "ls", "--source", "train", "--format", "csv")
    assert code == 0, text
    rows = [line.split(",")[0] for line in text.strip().splitlines()[1:]]
    assert set(rows) == {"train"} and len(rows) == 2
    code, text = _run(capsys, "verify", "--catalog", out, "--source", "train", "validate", "--quick")
    assert code == 0, text
    code, text = _run(capsys, "verify", "--catalog", out, "--source", "sample", "--quick")
    assert code == 3 and "NOT BUILT" in text, text  # named and not built
    code, text = _run(capsys, "verify", "--catalog", out, "--source", "train_full", "--quick")
    assert code == 3 and "--source train_full" in text, text  # the build it names builds the opt-in source
    code, text = _run(capsys, "catalog", "--catalog", out, "query", "speed_mps >= 0", "--source", "train",
                      "--source", "validate", "--format", "csv")  # fmt: skip
    assert code == 0, text
    header, *lines = text.strip().splitlines()
    assert header.startswith("source,") and {line.split(",")[0] for line in lines} == {"train", "validate"}
    # the expression after --source is the expression, not a second source name
    code, text = _run(capsys, "catalog", "--catalog", out, "query", "--source", "train", "speed_mps >= 0",
                      "--format", "csv")  # fmt: skip
    assert code == 0, text
    header, *lines = text.strip().splitlines()
    split = header.split(",").index("split")
    assert lines and {line.split(",")[split] for line in lines} == {"train"}, text
    code, text = _run(capsys, "catalog", "--catalog", out, "describe", "--source", "train", "--source", "validate")
    assert code == 0 and "source train," in text and "source validate," in text, text
    code, text = _run(capsys, "gc", "--catalog", out, "--source", "train", "--dry-run")
    assert code == 0 and "would remove 0 file(s)" in text, text
    code, text = _run(capsys, "build", "--catalog", out, "--source", "nope", "--workers", "0")
    assert code == 2 and "unknown source 'nope'" in text


def test_gc_source_removes_only_that_sources_garbage(download, tmp_path, capsys):
    out, cache = _small_catalog(capsys, download, tmp_path, ["none"])
    argv = ("build", "--catalog", out, "--source", "sample", "validate", "--workers", "0", "--no-progress")
    assert _run(capsys, *argv)[0] == 0
    for name in ("sample", "validate"):  # an old output of each source
        (cache / "sources" / name / "static" / "old.000000000000.samples.parquet").write_bytes(b"x")
    code, text = _run(capsys, "gc", "--catalog", out, "--source", "validate")
    assert code == 0 and "removed 1 file(s)" in text, text
    assert (cache / "sources" / "sample" / "static" / "old.000000000000.samples.parquet").exists()
    assert not (cache / "sources" / "validate" / "static" / "old.000000000000.samples.parquet").exists()


def test_a_plain_build_leaves_the_opt_in_source_out(download, tmp_path, capsys):
    out = tmp_path / "lyft.yaml"
    assert _run(capsys, "init", download, "--out", out, "--cache", tmp_path / "cache")[0] == 0
    code, text = _run(capsys, "build", "--catalog", out, "--dry-run")
    assert code == 0 and "not built: train_full (name them with --source NAME" in text, text


def test_a_folder_that_is_not_the_download_keeps_one_source_per_store(real_sample_dir, tmp_path, capsys):
    out = tmp_path / "c.yaml"
    code, text = _run(capsys, "init", real_sample_dir, "--out", out)
    assert code == 0, text
    doc = yaml.safe_load(out.read_text())
    assert set(doc["sources"]) == {"single_scene"} and "default_sources" not in doc
    assert doc["shards"] == {"samples_per_shard": 2048}


def test_two_stores_of_one_name_are_refused_not_replaced(tmp_path, capsys):
    for sub in ("a", "b"):
        shutil.copytree(CHOPPED / "validate.zarr", tmp_path / "data" / sub / "val.zarr")
    code, text = _run(capsys, "init", tmp_path / "data", "--out", tmp_path / "c.yaml")
    assert code == 2 and "two stores would be source 'val'" in text, text


L5KIT_CONFIG = "config.yaml"


def test_init_takes_features_from_an_l5kit_config(download, real_sample_dir, tmp_path, capsys):
    out = tmp_path / "lyft.yaml"
    code, text = _run(capsys, "init", download, "--out", out, "--l5kit-config", real_sample_dir / L5KIT_CONFIG)
    assert code == 0, text
    f = yaml.safe_load(out.read_text())["features"]
    # the sample config: 224² at 0.25 m/px, ego at (0.25, 0.5), 0 past frames, 50 future, threshold 0.5
    assert f["raster_size_px"] == [224, 224] and f["pixel_size_m"] == 0.25 and f["ego_center"] == [0.25, 0.5]
    assert (f["history_steps"], f["future_steps"], f["output_grid"]) == (1, 50, 56)
    assert f["filter_threshold"] == 0.5 and f["step_time_s"] == 0.1 and f["render_ego_history"] is True


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["raster_params"].update(map_type="py_satellite"), "raster_params.map_type"),
        (lambda d: d["model_params"].update(model_architecture="vectornet"), "model_params.model_architecture"),
        (lambda d: d["model_params"].pop("history_num_frames"), "model_params.history_num_frames"),
        (lambda d: d["raster_params"].update(raster_size=[226, 226]), "raster_params.raster_size"),
        (lambda d: d["raster_params"].update(raster_size=[224, 112]), "raster_params.raster_size"),
        (lambda d: d["raster_params"].update(pixel_size=[0.25, 0.5]), "raster_params.pixel_size"),
        (lambda d: d["model_params"].update(step_time=0.2), "model_params.step_time"),
        (lambda d: d["raster_params"].update(set_origin_to_bottom=False), "raster_params.set_origin_to_bottom"),
        (
            lambda d: d["raster_params"].update(disable_traffic_light_faces=True),
            "raster_params.disable_traffic_light_faces",
        ),
        (lambda d: d["raster_params"].pop("ego_center"), "raster_params.ego_center"),
    ],
)
def test_an_l5kit_setting_without_equivalent_is_refused_naming_its_key(
    edit, key, download, real_sample_dir, tmp_path, capsys
):
    doc = yaml.safe_load((real_sample_dir / L5KIT_CONFIG).read_text())
    edit(doc)
    cfg = tmp_path / "l5kit.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    out = tmp_path / "lyft.yaml"
    code, text = _run(capsys, "init", download, "--out", out, "--l5kit-config", cfg)
    assert code == 2 and f"key '{key}" in text and len(text.strip().splitlines()) == 1, text
    assert not out.exists()


def test_the_download_one_folder_down_is_still_the_download(download, tmp_path, capsys):
    """As Kaggle unpacks it: DATASET_DIR/lyft-motion-prediction-autonomous-vehicles/scenes/…"""
    inner = tmp_path / "data" / "lyft-motion-prediction-autonomous-vehicles"
    shutil.copytree(download, inner)
    out = tmp_path / "lyft.yaml"
    code, text = _run(capsys, "init", tmp_path / "data", "--out", out)
    assert code == 0, text
    src = yaml.safe_load(out.read_text())["sources"]
    assert set(src) == {"sample", "train", "train_full", "validate", "validate_chopped_100", "test"}
    assert src["test"]["mask"] == str(inner / "scenes" / "mask.npz")
    assert src["validate"]["store"] == str(inner / "scenes" / "validate.zarr")
    assert f"aerial_map {inner / 'aerial_map'}" in " ".join(text.split())
