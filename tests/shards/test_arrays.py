"""The fast per-sample reader returns exactly what zarr itself reads, and fails clearly on damage."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from lyftprep.errors import CacheError
from lyftprep.schemas.shards import ArrayField, ArrayGroup
from lyftprep.shards.arrays import ArrayGroupReader, ArrayGroupWriter

GROUP = ArrayGroup(
    name="t",
    version=1,
    doc="test",
    samples_per_file=4,
    arrays=(
        ArrayField("lab", "label", ("P", 8, 8), "labels"),
        ArrayField("vec", "float32", ("A", 3), "vectors"),
    ),
)


def _write(path, n, s_max=10):
    rng = np.random.default_rng(0)
    dims = {"P": 3, "A": 5, "S": s_max}
    w = ArrayGroupWriter(str(path), GROUP, n, dims)
    lab = rng.integers(0, s_max, size=(n, 3, 8, 8)).astype(w.arrays["lab"].dtype)
    vec = rng.normal(size=(n, 5, 3)).astype(np.float32)
    for start in range(0, n, 4):
        w.write_block(start, {"lab": lab[start : start + 4], "vec": vec[start : start + 4]})
    return lab, vec


@pytest.mark.parametrize("s_max", [10, 300])
def test_fast_reads_equal_zarr(tmp_path, s_max):
    lab, vec = _write(tmp_path / "g.zarr", 10, s_max)
    reader = ArrayGroupReader(str(tmp_path / "g.zarr"))
    z = zarr.open_group(str(tmp_path / "g.zarr"), mode="r")
    assert z["lab"].dtype == (np.uint8 if s_max <= 255 else np.uint16)
    for i in range(10):
        np.testing.assert_array_equal(reader.read("lab", i), lab[i])
        np.testing.assert_array_equal(reader.read("lab", i), z["lab"][i])
        np.testing.assert_array_equal(reader.read("vec", i), vec[i])
    assert reader.attrs["n_samples"] == 10 and reader.attrs["dims"]["A"] == 5


def test_reader_survives_pickling(tmp_path):
    import pickle

    lab, _ = _write(tmp_path / "g.zarr", 6)
    reader = ArrayGroupReader(str(tmp_path / "g.zarr"))
    reader.read("lab", 0)
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(clone.read("lab", 5), lab[5])


def test_corrupt_shard_index_is_named(tmp_path):
    _write(tmp_path / "g.zarr", 8)
    shard = tmp_path / "g.zarr" / "vec" / "c" / "1" / "0" / "0"
    data = bytearray(shard.read_bytes())
    data[-10] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(CacheError, match=r"vec.*checksum mismatch"):
        ArrayGroupReader(str(tmp_path / "g.zarr")).read("vec", 5)


def test_truncated_shard_is_named(tmp_path):
    _write(tmp_path / "g.zarr", 8)
    shard = tmp_path / "g.zarr" / "lab" / "c" / "0" / "0" / "0" / "0"
    shard.write_bytes(shard.read_bytes()[:10])
    with pytest.raises(CacheError, match="truncated"):
        ArrayGroupReader(str(tmp_path / "g.zarr")).read("lab", 1)
