"""``lyftprep verify``: every file a reader trusts (the map raster included) against its manifest; a partly built
cache is checked for what it holds, "not built" apart from "corrupt", with the documented exit codes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from lyftprep.cache.folder import MANIFEST
from lyftprep.cache.fs import LocalCacheFS
from lyftprep.cache.manifest import verify_folder_output
from lyftprep.catalog import Catalog
from lyftprep.cli import main
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from tests.pipeline.conftest import write_catalog

NOISY = "idswitch-p0.5-N"
SOURCES = {"syn": {"synthetic": {"scenes": 1, "seed": 0, "frames": 30}}}  # a source with a map


@pytest.fixture(scope="module")
def partly_built(tmp_path_factory) -> Path:
    """A synthetic source with a map; only the setting `none` built."""
    root = tmp_path_factory.mktemp("verify")
    write_catalog(root / "catalog.yaml", SOURCES, ["none", NOISY])
    report = run_build(
        load_catalog(root / "catalog.yaml"), noise=["none"], workers=0, progress=False, log=lambda *_: None
    )
    assert report.failures == []
    return root


@pytest.fixture
def cache_copy(partly_built, tmp_path) -> Path:
    """A private copy of the partly built cache (tests damage it); returns its catalog."""
    root = tmp_path / "copy"
    shutil.copytree(partly_built, root)
    return root / "catalog.yaml"


def _verify(capsys, catalog: Path, *extra: str) -> tuple[int, str]:
    code = main(["verify", "--catalog", str(catalog), *extra])
    out = capsys.readouterr()
    return code, out.out + out.err


def _raster(catalog: Path) -> Path:
    path = Catalog.open(catalog).map_raster_path("syn")
    assert path is not None and path.is_dir()
    return path


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_partly_built_cache_verifies_with_the_unbuilt_setting_apart(cache_copy, capsys):
    code, out = _verify(capsys, cache_copy)
    assert code == 0 and "FAULT" not in out and "0 fault(s), 1 not built" in out
    assert f"NOT BUILT source syn, noise {NOISY}: run `lyftprep build --catalog" in out and f"--noise {NOISY}`" in out
    code, out = _verify(capsys, cache_copy, "--noise", "none")
    assert code == 0 and "NOT BUILT" not in out and "0 fault(s), 0 not built" in out


def test_a_setting_named_but_never_built_exits_3(cache_copy, capsys):
    code, out = _verify(capsys, cache_copy, "--noise", NOISY)
    assert code == 3 and "FAULT" not in out
    assert f"not built: source syn, noise {NOISY}: run `lyftprep build --catalog" in out
    code, out = _verify(capsys, cache_copy, "--noise", "none", "--noise", NOISY)  # repeated --noise accumulates
    assert code == 3 and f"noise {NOISY}" in out and "noise none:" not in out


def test_an_unknown_setting_is_bad_input(cache_copy, capsys):
    code, out = _verify(capsys, cache_copy, "--noise", "idswitch-p0.9-N")
    assert code == 2 and "unknown noise setting 'idswitch-p0.9-N'" in out


def test_nothing_built_exits_3(tmp_path, capsys):
    write_catalog(tmp_path / "catalog.yaml", SOURCES, ["none", NOISY])
    code, out = _verify(capsys, tmp_path / "catalog.yaml")
    assert code == 3 and "FAULT" not in out and "NOT BUILT source syn: run `lyftprep build --catalog" in out


def test_a_flipped_byte_in_a_map_raster_tile_is_a_fault(cache_copy, capsys):
    raster = _raster(cache_copy)
    tile = sorted((raster / "rgb" / "c").rglob("*"))[-1]
    assert tile.is_file()
    _flip_a_byte(tile)
    code, out = _verify(capsys, cache_copy, "--noise", "none")
    assert code == 2 and f"FAULT {tile}: sha256 differs from the manifest" in out
    assert f"rm -r '{raster}'" in out and "`lyftprep build --catalog" in out
    assert any(str(tile) == p.where for p in verify_catalog(Catalog.open(cache_copy)).faults)


def test_a_raster_without_a_manifest_is_reported_then_rebuilt(cache_copy, capsys):
    raster = _raster(cache_copy)
    (raster / MANIFEST).unlink()
    code, out = _verify(capsys, cache_copy)
    assert code == 2 and f"FAULT {raster}: missing or unreadable {MANIFEST}" in out
    run_build(load_catalog(cache_copy), noise=["none"], workers=0, progress=False, log=lambda *_: None)
    assert verify_folder_output(LocalCacheFS(str(raster.parent)), raster.name) == []
    assert _verify(capsys, cache_copy, "--noise", "none")[0] == 0


def test_a_missing_raster_is_a_fault(cache_copy, capsys):
    raster = _raster(cache_copy)
    shutil.rmtree(raster)
    code, out = _verify(capsys, cache_copy, "--noise", "none")
    assert code == 2 and f"FAULT {raster}: map raster of source syn is missing" in out


def test_a_file_listed_but_missing_is_a_fault_even_when_another_setting_is_unbuilt(cache_copy, capsys):
    folder = cache_copy.parent / "cache" / "sources" / "syn" / "noise" / "none"
    victim = sorted(folder.glob("*.identity.zarr.zip"))[0]
    victim.unlink()
    code, out = _verify(capsys, cache_copy)
    assert code == 2 and f"FAULT {victim}: listed in its manifest but missing" in out and "1 not built" in out
    shard = ".".join(victim.name.split(".")[:2])  # <store>.s<first>-<last>
    assert f"rm -r '{folder / (shard + '.identity.json')}'" in out  # the manifest vouching for it goes first
    code, out = _verify(capsys, cache_copy, "--noise", NOISY)  # not asked: the damaged setting is not checked
    assert code == 3 and "FAULT" not in out


def test_corrupt_synthetic_inputs_are_a_fault(cache_copy, capsys):
    meta = next((cache_copy.parent / "cache" / "inputs").iterdir()) / "meta.json"
    meta.write_text(meta.read_text().replace("]", " ]", 1))
    code, out = _verify(capsys, cache_copy, "--noise", "none")
    assert code == 2 and f"FAULT {meta}: s" in out


def test_help_documents_the_exit_codes(capsys):
    with pytest.raises(SystemExit):
        main(["verify", "--help"])
    text = capsys.readouterr().out
    assert "exit codes:" in text and "0  everything checked is intact" in text
    assert "2  a fault" in text and "3  nothing was damaged" in text


def test_verify_folder_names_a_missing_folder(tmp_path):
    assert [p.problem for p in verify_folder_output(LocalCacheFS(str(tmp_path)), "nope")] == ["missing folder"]


def test_a_map_file_gone_is_named(tmp_path, capsys):
    catalog = write_catalog(tmp_path / "catalog.yaml", SOURCES, ["none"])  # a fresh build: its index names this pb
    run_build(load_catalog(catalog), workers=0, progress=False, log=lambda *_: None)
    pb = next((tmp_path / "cache" / "inputs").iterdir()) / "semantic_map.pb"
    pb.unlink()
    code, out = _verify(capsys, catalog)
    assert code == 2 and f"FAULT {pb}: listed in the manifest but missing" in out
    assert f"FAULT map file '{pb}': cannot locate the map raster: cannot read" in out
