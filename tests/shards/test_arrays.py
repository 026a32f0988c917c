"""A group file is a zarr 3 group in one zip: zarr reads what we write, our fast reads equal zarr's, damage is named."""

from __future__ import annotations

import pickle
import zipfile

import numpy as np
import pytest
import zarr
from zarr.storage import ZipStore

from lyftprep.errors import CacheError
from lyftprep.schemas.shards import ArrayField, ArrayGroup
from lyftprep.shards.arrays import ArrayGroupReader, ArrayGroupWriter
from lyftprep.shards.files import shard_files

GROUP = ArrayGroup(
    name="t",
    version=1,
    doc="test",
    arrays=(
        ArrayField("lab", "label", ("P", 8, 8), "labels"),
        ArrayField("vec", "float32", ("A", 3), "vectors"),
    ),
)


def _write(path, n, s_max=10, short=None):
    rng = np.random.default_rng(0)
    dims = {"P": 3, "A": 5, "S": s_max}
    w = ArrayGroupWriter(GROUP, n, dims)
    lab = rng.integers(0, s_max, size=(n, 3, 8, 8)).astype(w.dtype("lab"))
    vec = rng.normal(size=(n, 5, 3)).astype(np.float32)
    for i in range(n):
        v = vec[i] if short is None else vec[i, :short]  # padded back to A by the writer
        w.add({"lab": lab[i], "vec": v})
    if short is not None:
        vec[:, short:] = 0
    w.finish(str(path))
    return lab, vec


@pytest.mark.parametrize("s_max", [10, 300])
def test_fast_reads_equal_zarr(tmp_path, s_max):
    lab, vec = _write(tmp_path / "g.zip", 10, s_max, short=3)
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    z = zarr.open_group(ZipStore(str(tmp_path / "g.zip"), mode="r"), mode="r")
    assert z["lab"].dtype == (np.uint8 if s_max <= 255 else np.uint16)
    assert z["lab"].shape == (10, 3, 8, 8) and z.attrs["dims"]["A"] == 5
    for i in range(10):
        np.testing.assert_array_equal(reader.read("lab", i), lab[i])
        np.testing.assert_array_equal(reader.read("lab", i), z["lab"][i])
        np.testing.assert_array_equal(reader.read("vec", i), vec[i])
        np.testing.assert_array_equal(reader.read("vec", i), z["vec"][i])
    assert reader.attrs["n_samples"] == 10 and reader.attrs["dims"]["A"] == 5
    out = np.empty((3, 8, 8), dtype=reader.dtype("lab"))
    assert reader.read("lab", 4, out=out) is out


def test_read_many_equals_single_reads_through_one_lookup(tmp_path):
    """A sample's arrays in one call: the same values as one read each, the file looked up once, buffers used
    where given, an unknown name refused by name; the zarr path (a file without our layout) answers the same."""
    lab, vec = _write(tmp_path / "g.zip", 6)
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    reader.read("lab", 0)  # opened and parsed
    cache = shard_files()
    acquire = cache._acquire
    calls = []

    def counting(*args, **kwargs):
        calls.append(args[0])
        return acquire(*args, **kwargs)

    cache._acquire = counting
    try:
        out = np.empty((5, 3), dtype=np.float32)
        got = reader.read_many(("lab", "vec"), 4, {"vec": out})
    finally:
        cache._acquire = acquire
    assert calls == [str(tmp_path / "g.zip")]
    assert got["vec"] is out
    np.testing.assert_array_equal(got["lab"], lab[4])
    np.testing.assert_array_equal(got["vec"], vec[4])
    with pytest.raises(CacheError, match="no array 'nope'"):
        reader.read_many(("lab", "nope"), 0)
    with zipfile.ZipFile(tmp_path / "g.zip") as src, zipfile.ZipFile(tmp_path / "plain.zip", "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    plain = ArrayGroupReader(str(tmp_path / "plain.zip")).read_many(("vec", "lab"), 2)
    np.testing.assert_array_equal(plain["lab"], lab[2])
    np.testing.assert_array_equal(plain["vec"], vec[2])


LATE = ArrayGroup(
    name="late",
    version=1,
    doc="test",
    arrays=(
        ArrayField("blk", "label", ("L", 4, 4), "blocks, their count known only once every sample is made"),
        ArrayField("num", "int32", ("L",), "their numbers"),
        ArrayField("vec", "float32", ("A", 3), "vectors"),
    ),
)


@pytest.mark.parametrize("s_max", [10, 300])
def test_a_late_dim_is_the_shards_maximum_and_shorter_samples_are_zero_padded(tmp_path, s_max):
    """``L`` is not in the writer's dims: each sample brings its own count; the file holds them padded to the
    largest (at least 1), as zarr reads it too."""
    rng = np.random.default_rng(1)
    counts = [3, 0, 7, 1, 7, 2]
    w = ArrayGroupWriter(LATE, len(counts), {"A": 2, "S": s_max})
    dtype = w.dtype("blk")
    samples = []
    for c in counts:
        blk = rng.integers(1, s_max, size=(c, 4, 4)).astype(np.int64)  # cast to the label dtype by the writer
        num = rng.integers(1, 1000, size=c).astype(np.int32)
        samples.append((blk, num))
        w.add({"blk": blk, "num": num, "vec": rng.normal(size=(2, 3)).astype(np.float32)})
    with pytest.raises(ValueError, match="inner shape"):
        ArrayGroupWriter(LATE, 1, {"A": 2, "S": s_max}).add({"blk": np.zeros((2, 4, 5)), "num": [1, 2], "vec": []})
    w.finish(str(tmp_path / "g.zip"))
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    z = zarr.open_group(ZipStore(str(tmp_path / "g.zip"), mode="r"), mode="r")
    assert reader.attrs["dims"]["L"] == 7 and z["blk"].shape == (6, 7, 4, 4) and z["num"].shape == (6, 7)
    for i, (blk, num) in enumerate(samples):
        got_blk, got_num = reader.read("blk", i), reader.read("num", i)
        assert got_blk.dtype == dtype and got_blk.shape == (7, 4, 4)
        np.testing.assert_array_equal(got_blk[: len(blk)], blk)
        np.testing.assert_array_equal(got_num[: len(num)], num)
        assert not got_blk[len(blk) :].any() and not got_num[len(num) :].any()
        np.testing.assert_array_equal(z["blk"][i], got_blk)
        np.testing.assert_array_equal(z["num"][i], got_num)
    empty = ArrayGroupWriter(LATE, 1, {"A": 2, "S": 3})
    empty.add({"blk": np.zeros((0, 4, 4)), "num": np.zeros(0), "vec": np.zeros((0, 3))})
    empty.finish(str(tmp_path / "e.zip"))
    assert ArrayGroupReader(str(tmp_path / "e.zip")).attrs["dims"]["L"] == 1


def test_late_chunks_padded_by_appended_zero_blocks_past_the_zstd_block_size(tmp_path):
    """A late chunk's frame is closed by appending zero blocks (RLE, ≤ 128 KiB each): samples whose own data and
    whose padding both span several zstd blocks read back exactly, through our reader and through zarr."""
    rng = np.random.default_rng(2)
    counts = [20_000, 10, 0, 9_000]  # × 16 B a row: 320 kB of data, ~312 kB of padding
    w = ArrayGroupWriter(LATE, len(counts), {"A": 2, "S": 200})
    blks = [rng.integers(0, 200, size=(c, 4, 4)).astype(np.uint8) for c in counts]
    for blk in blks:
        w.add({"blk": blk, "num": np.arange(1, len(blk) + 1, dtype=np.int32), "vec": np.zeros((2, 3), np.float32)})
    w.finish(str(tmp_path / "g.zip"))
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    z = zarr.open_group(ZipStore(str(tmp_path / "g.zip"), mode="r"), mode="r")
    for i, blk in enumerate(blks):
        want = np.zeros((20_000, 4, 4), dtype=np.uint8)
        want[: len(blk)] = blk
        np.testing.assert_array_equal(reader.read("blk", i), want)
        np.testing.assert_array_equal(z["blk"][i], want)
        assert int(np.count_nonzero(reader.read("num", i))) == len(blk)


def test_only_a_leading_dim_may_be_late():
    bad = ArrayGroup("bad", 1, (ArrayField("x", "int32", (4, "L"), "late inner dim"),), "test")
    with pytest.raises(ValueError, match="only a leading dim"):
        ArrayGroupWriter(bad, 1, {})


def test_one_file_per_group_and_equal_inputs_give_equal_bytes(tmp_path):
    _write(tmp_path / "a.zip", 6)
    _write(tmp_path / "b.zip", 6)
    assert (tmp_path / "a.zip").read_bytes() == (tmp_path / "b.zip").read_bytes()
    names = zipfile.ZipFile(tmp_path / "a.zip").namelist()
    assert sorted(names) == ["lab/c/0/0/0/0", "lab/zarr.json", "vec/c/0/0/0", "vec/zarr.json", "zarr.json"]


def test_a_file_rewritten_by_zarr_is_still_read(tmp_path):
    """Without our layout comment (any other writer), reads go through zarr and give the same values."""
    lab, _ = _write(tmp_path / "g.zip", 4)
    with zipfile.ZipFile(tmp_path / "g.zip") as src, zipfile.ZipFile(tmp_path / "plain.zip", "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    np.testing.assert_array_equal(ArrayGroupReader(str(tmp_path / "plain.zip")).read("lab", 3), lab[3])


def test_reader_survives_pickling(tmp_path):
    lab, _ = _write(tmp_path / "g.zip", 6)
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    reader.read("lab", 0)
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(clone.read("lab", 5), lab[5])


def _flip(path, member: str, lo: int, hi: int, mask: int) -> None:
    """XOR bytes ``lo`` … ``hi − 1`` of a zip member's stored data with ``mask``, in place, and drop the reader's
    open copy of the file (a damaged file as a reader meets it)."""
    info = zipfile.ZipFile(path).getinfo(member)
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename)  # past the local file header (fixed 30 bytes + name)
    for i in range(start + lo, start + hi):
        data[i] ^= mask
    path.write_bytes(bytes(data))
    shard_files().forget(str(path))


def test_corrupt_shard_index_is_named(tmp_path):
    _write(tmp_path / "g.zip", 8)
    path = tmp_path / "g.zip"
    size = zipfile.ZipFile(path).getinfo("vec/c/0/0/0").file_size
    _flip(path, "vec/c/0/0/0", size - 10, size - 9, 0xFF)  # inside the index
    with pytest.raises(CacheError, match=r"vec.*checksum mismatch"):
        ArrayGroupReader(str(path)).read("vec", 5)


def test_truncated_or_missing_file_is_named(tmp_path):
    _write(tmp_path / "g.zip", 8)
    path = tmp_path / "g.zip"
    path.write_bytes(path.read_bytes()[:-200])
    shard_files().forget(str(path))
    with pytest.raises(CacheError, match=r"g\.zip"):
        ArrayGroupReader(str(path)).read("lab", 1)
    with pytest.raises(CacheError, match="missing"):
        ArrayGroupReader(str(tmp_path / "nope.zip")).read("lab", 1)


def test_a_damaged_chunk_is_named_not_returned(tmp_path):
    """Bytes of a chunk's compressed data changed: the read fails naming the file and array (never garbage)."""
    _write(tmp_path / "g.zip", 8)
    path = tmp_path / "g.zip"
    _flip(path, "lab/c/0/0/0/0", 4, 40, 0x5A)  # inside the first chunk's frame (past its magic number)
    with pytest.raises(CacheError, match=r"g\.zip.*'lab'"):
        ArrayGroupReader(str(path)).read("lab", 0)


def test_an_empty_late_sample_costs_no_chunk_bytes(tmp_path):
    """A sample whose late array is empty writes no chunk (its index entry says empty): zarr and the reader
    read zeros, and the shard is exactly the non-empty chunks longer than an all-empty one."""
    rows = [np.arange(8, dtype=np.int32).reshape(4, 2), np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int32)]
    group = ArrayGroup("g", 1, (ArrayField("diff", "int32", ("D", 2), "pairs"),), "test")
    w = ArrayGroupWriter(group, len(rows), {})
    for r in rows:
        w.add({"diff": r})
    w.finish(str(tmp_path / "g.zip"))
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    z = zarr.open_group(ZipStore(str(tmp_path / "g.zip"), mode="r"), mode="r")
    for i, r in enumerate(rows):
        np.testing.assert_array_equal(reader.read("diff", i)[: len(r)], r)
        assert not reader.read("diff", i)[len(r) :].any()
        np.testing.assert_array_equal(z["diff"][i], reader.read("diff", i))
    with zipfile.ZipFile(tmp_path / "g.zip") as zf:
        (name,) = [n for n in zf.namelist() if n.startswith("diff/c")]
        shard = zf.read(name)
    index = np.frombuffer(shard[-4 - 16 * len(rows) : -4], dtype="<u8").reshape(len(rows), 2)
    assert (index[1:] == np.iinfo(np.uint64).max).all()  # the empty samples: no chunk
    assert len(shard) == int(index[0, 1]) + 16 * len(rows) + 4


BLOCKED = ArrayGroup(
    name="b",
    version=1,
    doc="test",
    arrays=(
        ArrayField("vec", "float32", ("A", 3), "per sample"),
        ArrayField("row", "float64", ("N", 2), "per block", per="block"),
    ),
)


@pytest.mark.parametrize("n_samples, n_blocks", [(7, 3), (2, 5)])
def test_per_block_arrays_have_their_own_count(tmp_path, n_samples, n_blocks):
    """A ``per="block"`` array holds one chunk per block (more or fewer than samples); zarr reads them too."""
    rng = np.random.default_rng(1)
    w = ArrayGroupWriter(BLOCKED, n_samples, {"A": 4, "N": 6}, n_blocks)
    vec = rng.normal(size=(n_samples, 4, 3)).astype(np.float32)
    rows = [rng.normal(size=(rng.integers(1, 7), 2)) for _ in range(n_blocks)]
    for b in rows:
        w.add_block({"row": b})
    for v in vec:
        w.add({"vec": v})
    with pytest.raises(ValueError, match="more than the declared"):
        w.add_block({"row": rows[0]})
    w.finish(str(tmp_path / "g.zip"))
    reader = ArrayGroupReader(str(tmp_path / "g.zip"))
    z = zarr.open_group(ZipStore(str(tmp_path / "g.zip"), mode="r"), mode="r")
    assert z["row"].shape == (n_blocks, 6, 2) and z["vec"].shape == (n_samples, 4, 3)
    assert reader.attrs["n_blocks"] == n_blocks
    for b, r in enumerate(rows):
        padded = np.zeros((6, 2))
        padded[: len(r)] = r
        np.testing.assert_array_equal(reader.read("row", b), padded)
        np.testing.assert_array_equal(z["row"][b], padded)
    for i in range(n_samples):
        np.testing.assert_array_equal(reader.read("vec", i), vec[i])
    with pytest.raises(IndexError, match="block"):
        reader.read("row", n_blocks)
    # consecutive blocks in one read of their bytes: what one-by-one reads and zarr give, any span
    for first in range(n_blocks):
        for n in range(1, n_blocks - first + 1):
            got = reader.read_chunks(("row",), first, n)["row"]
            assert len(got) == n
            for k, g in enumerate(got):
                np.testing.assert_array_equal(g, z["row"][first + k])
    with pytest.raises(IndexError, match="block"):
        reader.read_chunks(("row",), n_blocks - 1, 2)


def test_read_chunks_of_empty_damaged_and_zarr_rewritten_files(tmp_path):
    """A span with empty chunks reads them as zeros; a damaged chunk in a span is named, not returned; a file
    rewritten by zarr (no layout comment) is read chunk by chunk through zarr, the same values."""
    rows = [np.arange(8, dtype=np.int32).reshape(4, 2), np.zeros((0, 2), np.int32), np.ones((2, 2), np.int32)]
    group = ArrayGroup("g", 1, (ArrayField("diff", "int32", ("D", 2), "pairs"),), "test")
    w = ArrayGroupWriter(group, len(rows), {})
    for r in rows:
        w.add({"diff": r})
    path = tmp_path / "g.zip"
    w.finish(str(path))
    reader = ArrayGroupReader(str(path))
    one_by_one = [reader.read("diff", i) for i in range(len(rows))]
    got = reader.read_chunks(("diff",), 0, len(rows))["diff"]
    assert not got[1].any()
    for g, e in zip(got, one_by_one, strict=True):
        np.testing.assert_array_equal(g, e)
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp_path / "plain.zip", "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    plain = ArrayGroupReader(str(tmp_path / "plain.zip")).read_chunks(("diff",), 1, 2)["diff"]
    for g, e in zip(plain, one_by_one[1:], strict=True):
        np.testing.assert_array_equal(g, e)
    (name,) = [n for n in zipfile.ZipFile(path).namelist() if n.startswith("diff/c")]
    _flip(path, name, 4, 12, 0x5A)  # inside the first chunk's frame (past its magic number)
    with pytest.raises(CacheError, match=r"g\.zip.*'diff'.*chunk 0"):
        ArrayGroupReader(str(path)).read_chunks(("diff",), 0, 3)


def test_every_declared_block_must_be_added(tmp_path):
    w = ArrayGroupWriter(BLOCKED, 1, {"A": 4, "N": 6}, 2)
    w.add({"vec": np.zeros((4, 3), np.float32)})
    w.add_block({"row": np.zeros((1, 2))})
    with pytest.raises(ValueError, match="1 blocks added, 2 declared"):
        w.finish(str(tmp_path / "g.zip"))
