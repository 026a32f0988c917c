"""Per-sample tensor groups as zarr 3 arrays: one inner chunk per sample, grouped into shard files.

zarr creates every array and its metadata, so any zarr 3 reader opens a shard. The chunk bytes themselves are
encoded here, for exactly one codec chain (``sharding_indexed``: inner ``bytes`` + ``zstd``, index ``bytes`` +
``crc32c`` at the end), because zarr's own path is far slower for this access pattern on this machine:
writing a 32-sample block of 11 × 512² label rasters costs ~11 ms per sample through ``Array.__setitem__``
against ~0.45 ms for the zstd encode itself, and reading one sample through zarr costs ~1.7 ms against
~0.4 ms for one ranged read and one decode. Tests check that zarr reads back exactly what was written and that
the fast reader equals zarr's reads; arrays with any other metadata are read through zarr.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Mapping
from typing import Any

import numcodecs
import numpy as np
import zarr
from google_crc32c import value as crc32c_value
from zarr.codecs import ZstdCodec

from lyftprep.errors import CacheError
from lyftprep.schemas.shards import ArrayGroup

ZSTD_LEVEL = 1
_MAX_U64 = np.uint64(2**64 - 1)


def resolve_shape(group: ArrayGroup, name: str, dims: Mapping[str, int]) -> tuple[int, ...]:
    """Inner shape of array ``name`` with its symbolic dims (A, P, H, W, …) resolved."""
    return tuple(int(dims[d]) if isinstance(d, str) else int(d) for d in group.field(name).dims)


def resolve_dtype(group: ArrayGroup, name: str, dims: Mapping[str, int]) -> np.dtype:
    dtype = group.field(name).dtype
    if dtype == "label":
        return np.dtype(np.uint8 if int(dims.get("S", 0)) <= 255 else np.uint16)
    return np.dtype(dtype)


def encode_shard(chunks: list[bytes], n_chunks: int) -> bytes:
    """A zarr ``sharding_indexed`` shard file: inner chunks, then the (offset, nbytes) index and its crc32c.

    ``chunks`` are already-encoded inner chunks for positions 0 … len − 1; positions up to ``n_chunks`` that are
    missing are marked empty (read back as the fill value).
    """
    index = np.full((n_chunks, 2), _MAX_U64, dtype="<u8")
    offset = 0
    for i, chunk in enumerate(chunks):
        index[i] = (offset, len(chunk))
        offset += len(chunk)
    raw_index = index.tobytes()
    return b"".join(chunks) + raw_index + crc32c_value(raw_index).to_bytes(4, "little")


class ArrayGroupWriter:
    """Create a group's arrays for ``n_samples`` samples and write their shard files block by block.

    A block is the samples of one shard file (``group.samples_per_file``), encoded sample by sample as they
    come (:meth:`add`) so memory holds one block of compressed chunks, never a block of raw rasters.
    """

    def __init__(self, path: str, group: ArrayGroup, n_samples: int, dims: Mapping[str, int]) -> None:
        self.path = path
        self.group = group
        self.n_samples = int(n_samples)
        self.dims = dict(dims)
        self.per_file = group.samples_per_file
        root = zarr.open_group(path, mode="w", zarr_format=3)
        root.attrs.update({"group": group.name, "version": group.version, "dims": self.dims, "n_samples": n_samples})
        self.arrays: dict[str, Any] = {}
        for f in group.arrays:
            inner = resolve_shape(group, f.name, dims)
            self.arrays[f.name] = root.create_array(
                f.name,
                shape=(max(self.n_samples, 1), *inner),
                chunks=(1, *inner),
                shards=(self.per_file, *inner),
                dtype=resolve_dtype(group, f.name, dims),
                compressors=ZstdCodec(level=ZSTD_LEVEL),
                fill_value=0,
                attributes={"columns": list(f.columns), "doc": f.doc},
            )

        self._zstd = numcodecs.Zstd(level=ZSTD_LEVEL)
        self._pending: dict[str, list[bytes]] = {name: [] for name in self.arrays}
        self._block = 0
        self._shapes = {f.name: resolve_shape(group, f.name, dims) for f in group.arrays}
        self._dtypes = {f.name: resolve_dtype(group, f.name, dims) for f in group.arrays}

    def add(self, sample: Mapping[str, np.ndarray]) -> None:
        """Append one sample (each array padded with zeros to the group's inner shape)."""
        for name in self.arrays:
            data = pad_to(np.asarray(sample[name]), self._shapes[name], self._dtypes[name])
            self._pending[name].append(self._zstd.encode(np.ascontiguousarray(data)))
        if len(self._pending[next(iter(self.arrays))]) == self.per_file:
            self.flush()

    def flush(self) -> None:
        """Write the pending block's shard files (call once more after the last sample)."""
        first = next(iter(self.arrays))
        if not self._pending[first]:
            return
        for name, chunks in self._pending.items():
            key = os.path.join(self.path, name, "c", str(self._block), *["0"] * len(self._shapes[name]))
            os.makedirs(os.path.dirname(key), exist_ok=True)
            with open(key, "wb") as fh:
                fh.write(encode_shard(chunks, self.per_file))
            self._pending[name] = []
        self._block += 1

    def write_block(self, start: int, block: Mapping[str, np.ndarray]) -> None:
        """Write ``block`` (arrays stacked on the sample axis) starting at sample ``start``."""
        if start != self._block * self.per_file:
            raise ValueError(f"blocks must be written in order: expected start {self._block * self.per_file}")
        n = next(iter(block.values())).shape[0]
        for i in range(n):
            self.add({name: block[name][i] for name in self.arrays})
        self.flush()


def pad_to(values: np.ndarray, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """Zero-pad ``values`` to ``shape`` (the shard's padded inner shape); no copy when it already fits."""
    if values.shape == shape and values.dtype == dtype:
        return values
    if any(v > s for v, s in zip(values.shape, shape)) or values.ndim != len(shape):
        raise ValueError(f"array of shape {values.shape} does not fit the padded shape {shape}")
    out = np.zeros(shape, dtype=dtype)
    out[tuple(slice(0, s) for s in values.shape)] = values
    return out


class _FastArray:
    """Direct reads of one array written by :class:`ArrayGroupWriter` (see the module docstring)."""

    def __init__(self, array_dir: str, meta: dict) -> None:
        self.dir = array_dir
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"])
        codec = meta["codecs"][0]["configuration"]
        self.per_file = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])  # samples per shard file
        self.inner = tuple(codec["chunk_shape"][1:])
        self.fill = meta.get("fill_value", 0)
        self._zstd = numcodecs.Zstd()
        self._index: dict[int, np.ndarray] = {}
        self._files: dict[int, Any] = {}
        self._pid = os.getpid()
        self._lock = threading.Lock()

    def _shard(self, shard: int) -> tuple[Any, np.ndarray] | None:
        if self._pid != os.getpid():  # forked into a DataLoader worker: never share file handles
            self._files.clear()
            self._index.clear()
            self._pid = os.getpid()
        if shard not in self._index:
            key = os.path.join(self.dir, "c", str(shard), *["0"] * len(self.inner))
            try:
                fh = open(key, "rb")  # kept open for later ranged reads
            except FileNotFoundError:
                return None
            n = self.per_file
            size = os.fstat(fh.fileno()).st_size
            nbytes = n * 16 + 4
            if size < nbytes:
                raise CacheError(f"shard file '{key}'", f"truncated ({size} bytes, index needs {nbytes})")
            raw = os.pread(fh.fileno(), nbytes, size - nbytes)
            if crc32c_value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                raise CacheError(f"shard file '{key}'", "index checksum mismatch (corrupt file)")
            self._index[shard] = np.frombuffer(raw[:-4], dtype="<u8").reshape(n, 2)
            self._files[shard] = fh
        return self._files[shard], self._index[shard]

    def read(self, sample: int, out: np.ndarray | None = None) -> np.ndarray:
        """Sample ``sample``'s inner chunk, decoded into ``out`` (C-contiguous, right shape and dtype) or a new
        writable array."""
        shard, local = divmod(int(sample), self.per_file)
        with self._lock:
            got = self._shard(shard)
        if out is None:
            out = np.empty(self.inner, dtype=self.dtype)
        elif out.shape != self.inner or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous {self.dtype} array of shape {self.inner}")
        if got is None:
            out.fill(self.fill)
            return out
        fh, index = got
        offset, nbytes = index[local]
        if offset == _MAX_U64:
            out.fill(self.fill)
            return out
        raw = os.pread(fh.fileno(), int(nbytes), int(offset))
        if len(raw) != int(nbytes):
            raise CacheError(f"shard file '{self.dir}' shard {shard}", f"truncated inner chunk {local}")
        try:
            self._zstd.decode(raw, out=out.reshape(-1).view(np.uint8))
        except Exception as exc:
            raise CacheError(f"shard file '{self.dir}' shard {shard}", f"undecodable chunk {local}: {exc}") from exc
        return out

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()
        self._files.clear()
        self._index.clear()


def _is_fast_layout(meta: dict) -> bool:
    try:
        codecs = meta["codecs"]
        if len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed":
            return False
        cfg = codecs[0]["configuration"]
        inner = [c["name"] for c in cfg["codecs"]]
        index = [c["name"] for c in cfg["index_codecs"]]
        little = all(c.get("configuration", {}).get("endian", "little") == "little" for c in cfg["codecs"])
        return (
            inner == ["bytes", "zstd"]
            and index == ["bytes", "crc32c"]
            and cfg.get("index_location", "end") == "end"
            and little
            and cfg["chunk_shape"][0] == 1
            and list(cfg["chunk_shape"][1:]) == list(meta["shape"][1:])
            and list(meta["chunk_grid"]["configuration"]["chunk_shape"][1:]) == list(meta["shape"][1:])
            and meta["chunk_key_encoding"]["name"] == "default"
            and meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/") == "/"
        )
    except (KeyError, IndexError, TypeError):
        return False


class ArrayGroupReader:
    """Random access to one sample of a group's arrays; opens lazily, safe to pickle into workers."""

    def __init__(self, path: str) -> None:
        self.path = str(path)
        self._arrays: dict[str, _FastArray | Any] = {}
        self._attrs: dict | None = None

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

    @property
    def attrs(self) -> dict:
        if self._attrs is None:
            try:
                with open(os.path.join(self.path, "zarr.json")) as fh:
                    self._attrs = json.load(fh).get("attributes", {})
            except (OSError, json.JSONDecodeError) as exc:
                raise CacheError(f"shard '{self.path}'", f"unreadable group metadata: {exc}") from exc
        return self._attrs

    def _array(self, name: str) -> _FastArray | Any:
        if name not in self._arrays:
            array_dir = os.path.join(self.path, name)
            try:
                with open(os.path.join(array_dir, "zarr.json")) as fh:
                    meta = json.load(fh)
            except (OSError, json.JSONDecodeError) as exc:
                raise CacheError(f"shard '{self.path}', array '{name}'", f"unreadable metadata: {exc}") from exc
            if _is_fast_layout(meta) and "://" not in self.path:
                self._arrays[name] = _FastArray(array_dir, meta)
            else:
                self._arrays[name] = zarr.open_array(array_dir, mode="r")
        return self._arrays[name]

    def dtype(self, name: str) -> np.dtype:
        return np.dtype(self._array(name).dtype)

    def read(self, name: str, sample: int, out: np.ndarray | None = None) -> np.ndarray:
        """One sample of array ``name`` (decoded into ``out`` when given)."""
        arr = self._array(name)
        if isinstance(arr, _FastArray):
            return arr.read(sample, out)
        data = np.asarray(arr[int(sample)])
        if out is None:
            return data.copy()
        out[...] = data
        return out

    def close(self) -> None:
        for arr in self._arrays.values():
            if isinstance(arr, _FastArray):
                arr.close()
        self._arrays.clear()
