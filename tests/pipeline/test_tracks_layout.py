"""The tracks tables as stored since tracks v3 (schemas/TRACKS.md): the dataset's rows once per shard, each setting
as its differences, rebuilt exactly on read; and a cache of the layout before it refused with the command that
rebuilds it, whose files ``lyftprep gc`` removes after that rebuild."""

from __future__ import annotations

import dataclasses
import shlex

import polars as pl
import pytest

from lyftprep.catalog import Catalog
from lyftprep.errors import CacheError
from lyftprep.io import open_store
from lyftprep.pipeline import dag, index
from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.pipeline.verify import verify_catalog
from lyftprep.schemas.shards import AGENT_INDEX, GROUP_VERSIONS, SAMPLE_INDEX, STATIC, TRACK_ROWS, TRACKS
from lyftprep.tracking import assign_identities
from lyftprep.tracking.table import tracks_frame
from tests.pipeline.conftest import write_catalog, write_small_store

SETTINGS = ["none", "idswitch-p0.5-N", "tracker-lyft-10hz"]


def _build(path) -> None:
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == [], report.failures


@pytest.fixture
def catalog(tmp_path):
    store = write_small_store(tmp_path / "data" / "scenes.zarr", n_scenes=2)
    return write_catalog(tmp_path / "catalog.yaml", {"toy": {"store": str(store), "split": "train"}}, SETTINGS)


def test_the_catalog_rebuilds_every_settings_full_table_from_its_differences(catalog):
    _build(catalog)
    cat = Catalog.open(catalog)
    store = open_store(str(catalog.parent / "data" / "scenes.zarr"))
    scenes = [store.read_scene(s) for s in range(2)]
    noise = catalog.parent / "cache" / "sources" / "toy" / "noise"
    for name in SETTINGS:
        setting = cat.config.setting(name)
        expected = pl.concat([tracks_frame(s, assign_identities(s, setting)) for s in scenes])
        got = cat.tracks("toy", name)
        assert got.equals(expected), name
        stored = pl.concat([pl.read_parquet(p) for p in sorted(noise.joinpath(name).glob("*.tracks.parquet"))])
        assert stored.columns == ["agent_row", "track_id", "confirmed"]
        differs = (expected["track_id"] != expected["track_id_true"]) | ~expected["confirmed"]
        assert stored.height == int(differs.sum()), name  # only the rows where the setting differs
    assert pl.concat([pl.read_parquet(p) for p in noise.joinpath("none").glob("*.tracks.parquet")]).height == 0


def _old_layout(monkeypatch, table: str) -> None:
    """This build under the layout before ``table``'s version: its stage's version and the recorded versions as
    they were (tracks v2: the full table per setting; no track_rows in the static stage)."""
    if table == "tracks":
        old = {**GROUP_VERSIONS, "tracks": TRACKS.version - 1}
        monkeypatch.setitem(dag.STAGE, "tracks", dataclasses.replace(dag.STAGE["tracks"], version=1 + 200))
    else:
        old = {k: v for k, v in GROUP_VERSIONS.items() if k != "track_rows"}
        version = 1 + STATIC.version * 100 + SAMPLE_INDEX.version * 10_000 + AGENT_INDEX.version * 1_000_000
        assert dag.STAGE["static"].version == version + TRACK_ROWS.version * 100_000_000
        monkeypatch.setitem(dag.STAGE, "static", dataclasses.replace(dag.STAGE["static"], version=version))
    monkeypatch.setattr(index, "GROUP_VERSIONS", old)
    monkeypatch.setattr(dag, "GROUP_VERSIONS", old)


@pytest.mark.parametrize("table", ["tracks", "track_rows"])
def test_a_cache_of_the_older_layout_is_refused_rebuilt_and_collected(catalog, monkeypatch, capsys, table):
    from lyftprep.cli import main

    cache = catalog.parent / "cache"
    with monkeypatch.context() as m:
        _old_layout(m, table)
        _build(catalog)
    old_files = {p for p in (cache / "sources").rglob("*") if p.is_file() and not p.name.endswith(".json")}
    cat = Catalog.open(catalog)
    readers = {  # every reader of the catalog: the sample index, a setting's agents, a setting's tracks
        "samples": lambda: cat.samples("toy"),
        "agents": lambda: cat.agents("toy", "idswitch-p0.5-N"),
        "tracks": lambda: cat.tracks("toy", "tracker-lyft-10hz"),
    }
    fixes = set()
    for read in readers.values():
        with pytest.raises(CacheError, match=r"another shard layout.*run `lyftprep build --catalog") as err:
            read()
        fixes.add(str(err.value).split("run `", 1)[1].split("`", 1)[0])
    argv = shlex.split(min(fixes, key=len))  # the whole catalog's build; a setting's reader names its setting
    assert argv[:2] == ["lyftprep", "build"] and "--noise" not in argv
    assert all(shlex.split(f)[: len(argv)] == argv for f in fixes)
    # First only two settings (``--noise``, as a user short of time would): the third keeps its old files
    assert main([*argv[1:], "--noise", "none", "idswitch-p0.5-N", "--workers", "0", "--no-progress"]) == 0
    rebuilt = Catalog.open(catalog)
    assert rebuilt.tracks("toy", "idswitch-p0.5-N").height > 0 and rebuilt.samples("toy").height > 0
    with pytest.raises(CacheError, match=r"run `lyftprep build --catalog .* --noise tracker-lyft-10hz`") as err:
        rebuilt.tracks("toy", "tracker-lyft-10hz")
    part = "track_rows.parquet" if table == "track_rows" else "tracks.parquet"
    bumped = {p for p in old_files if p.name.endswith(f".{part}")}
    assert bumped and not any(p.exists() for p in bumped if "tracker" not in str(p))  # rebuilt: replaced
    leftover = {p for p in old_files if p.exists() and "tracker-lyft-10hz" in str(p)}
    if table == "tracks":  # the tracker's old tracks and identity files, at fingerprints no longer current
        assert {p.name.split(".", 3)[-1] for p in leftover} >= {"tracks.parquet", "identity.zarr.zip"}
    capsys.readouterr()
    assert main(["gc", "--catalog", str(catalog)]) == 0
    out = capsys.readouterr().out
    # tracks v2 → v3 leaves the tracker's tracks and identity outputs at old fingerprints: garbage; the static
    # stage's bump (track_rows) is replaced by the rebuild itself, and the tracker's outputs stay current
    garbage = {p for p in leftover if p.parent.parent.name == "noise"} if table == "tracks" else set()
    assert f"removed {len(garbage)} file(s)" in out, out
    assert not any(p.exists() for p in garbage)  # gc collected the old layout's files
    assert not any(p.exists() for p in old_files if p.parent.name == "index")  # and the old source index's
    fix = str(err.value).split("run `", 1)[1].split("`", 1)[0]
    assert main([*shlex.split(fix)[1:], "--workers", "0", "--no-progress"]) == 0
    assert verify_catalog(Catalog.open(catalog)).faults == []  # what is left is what the catalog needs
    assert run_build(load_catalog(catalog), workers=0, progress=False, log=lambda *_: None).nothing_to_do
    full = Catalog.open(catalog)
    assert full.tracks("toy", "tracker-lyft-10hz").equals(cat_tracks(catalog, "tracker-lyft-10hz"))


def cat_tracks(catalog, name: str) -> pl.DataFrame:
    """The full tracks table of ``name`` computed from the scenes (what the cache must give back)."""
    store = open_store(str(catalog.parent / "data" / "scenes.zarr"))
    setting = load_catalog(catalog).setting(name)
    return pl.concat([tracks_frame(s, assign_identities(s, setting)) for s in map(store.read_scene, range(2))])


def test_an_identity_rebuild_reads_the_stored_diff_as_a_fresh_build_computes_it(catalog, tmp_path):
    """New feature parameters rebuild the identity stage but not the tracks (their fingerprint has no feature
    parameter): the task then rebuilds each setting's table from its stored diff and the scenes in memory, and
    what it writes equals a fresh build's."""
    import yaml

    _build(catalog)
    doc = yaml.safe_load(catalog.read_text())
    doc["features"] = {**doc["features"], "history_steps": 4}
    catalog.write_text(yaml.safe_dump(doc, sort_keys=False))
    report = run_build(load_catalog(catalog), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == [] and report.ran["identity"] > 0 and report.ran.get("tracks", 0) == 0, report.ran
    fresh = tmp_path / "fresh.yaml"
    fresh.write_text(yaml.safe_dump({**doc, "cache": "cache-fresh"}, sort_keys=False))
    _build(fresh)
    for name in SETTINGS:
        got, want = Catalog.open(catalog).agents("toy", name), Catalog.open(fresh).agents("toy", name)
        assert got.equals(want), name
        assert Catalog.open(catalog).tracks("toy", name).equals(Catalog.open(fresh).tracks("toy", name))
