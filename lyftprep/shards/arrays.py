"""Per-sample tensor groups: one zarr 3 group per shard, in one uncompressed zip file.

Every array of a group has shape ``(n_samples, *inner)``, one inner chunk per sample (zstd) and one zarr shard
holding all of the shard's samples (``sharding_indexed``), and the group's metadata and shards are the members
of one ``ZIP_STORED`` zip: ``zarr.open_group(zarr.storage.ZipStore(path))`` reads it like any zarr group, and a
shard of thousands of samples costs one file (inodes are what a 135k-scene cache runs out of first).

zarr creates the metadata; the chunk bytes are encoded here for exactly one codec chain (inner ``bytes`` +
``zstd``, index ``bytes`` + ``crc32c`` at the end), because zarr's own path is far slower for this access
pattern on this machine: ~11 ms per sample to write a block of 11 × 512² label rasters through
``Array.__setitem__`` against ~0.45 ms for the zstd encode itself, and ~1.7 ms to read one sample against
~0.4 ms for one ranged read and one decode. The zip's comment records where each array's shard lies, so a
reader needs one read of the file's tail to locate everything (no central-directory parse per open); tests
check that zarr reads back exactly what was written and that the fast reader equals zarr's reads. A file
without that comment (rewritten by another tool) is read through zarr.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import threading
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
import zstandard
from google_crc32c import value as crc32c_value
from zarr.codecs import ZstdCodec
from zarr.storage import MemoryStore

from lyftprep.errors import CacheError
from lyftprep.schemas.shards import ArrayGroup
from lyftprep.shards.files import OpenFile, RangedFile, ranged_files, read_exact, shard_files

ZSTD_LEVEL = 1
LAYOUT_FORMAT = "lyftprep-zarr-zip"
LAYOUT_VERSION = 1
_MAX_U64 = np.uint64(2**64 - 1)
_EMPTY_CHUNK = 2**64 - 1  # an index entry's offset for a chunk never written (as a Python int: compared per read)
_EOCD = b"PK\x05\x06"
_LOCAL_HEADER = 30  # bytes of a zip local file header before the name


def resolve_shape(group: ArrayGroup, name: str, dims: Mapping[str, int]) -> tuple[int, ...]:
    """Inner shape of array ``name`` with its symbolic dims (A, P, H, W, …) resolved."""
    return tuple(int(dims[d]) if isinstance(d, str) else int(d) for d in group.field(name).dims)


def resolve_dtype(group: ArrayGroup, name: str, dims: Mapping[str, int]) -> np.dtype:
    dtype = group.field(name).dtype
    if dtype == "label":
        return np.dtype(np.uint8 if int(dims.get("S", 0)) <= 255 else np.uint16)
    if dtype == "pool_index":  # pool indices, slots, steps (and their modular differences) of the shard
        big = max(int(dims.get("R", 0)), int(dims.get("S", 0)), int(dims.get("P", 0))) + 2
        return np.dtype(np.int16 if big <= np.iinfo(np.int16).max else np.int32)
    if dtype == "centroid":  # XYB: the bytes of a stored world coordinate (4 where all are exactly float32)
        return np.dtype(np.float32 if int(dims.get("XYB", 8)) == 4 else np.float64)
    if dtype == "block_number":  # a label block's number (or a difference of two) fits uint16 in common rasters
        hb, wb = -(-int(dims.get("H", 0)) // 16), -(-int(dims.get("W", 0)) // 16)
        return np.dtype(np.uint16 if int(dims.get("P", 0)) * hb * wb < 65_535 else np.int32)
    return np.dtype(dtype)


def encode_shard(chunks: list[bytes | None], n_chunks: int) -> bytes:
    """A zarr ``sharding_indexed`` shard: inner chunks, then the (offset, nbytes) index and its crc32c.

    ``chunks`` are already-encoded inner chunks for positions 0 … len − 1; a None chunk and the positions up to
    ``n_chunks`` that are missing are marked empty (read back as the fill value, 0).
    """
    index = np.full((n_chunks, 2), _MAX_U64, dtype="<u8")
    offset = 0
    for i, chunk in enumerate(chunks):
        if chunk is None:
            continue
        index[i] = (offset, len(chunk))
        offset += len(chunk)
    raw_index = index.tobytes()
    return b"".join(c for c in chunks if c is not None) + raw_index + crc32c_value(raw_index).to_bytes(4, "little")


# zstd frame format (RFC 8878, 3.1.1.2): a block is a 3-byte little-endian header (bit 0: last block, bits 1-2:
# type, bits 3-23: size) and its content; an RLE block repeats its one content byte `size` times, up to the
# frame's block maximum, min(window, 128 KiB)
_RLE_BLOCK = 1
_MAX_BLOCK = 128 << 10
_LAST_EMPTY_BLOCK = b"\x01\x00\x00"  # a raw block of 0 bytes that ends the frame


def _open_frame(zstd: zstandard.ZstdCompressor, data: np.ndarray) -> bytes:
    """``data`` compressed as a zstd frame left open for more blocks: no content size in its header, every block
    flushed, none marked last (:func:`_zero_blocks` closes it). ``zstd`` must not write content sizes."""
    frame = zstd.compressobj()
    head = frame.compress(memoryview(data).cast("B"))
    out = head + frame.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
    if zstandard.get_frame_parameters(out).window_size < _MAX_BLOCK:  # the level's window is 512 KiB; never here
        raise ValueError("zstd window smaller than a block: cannot append padding blocks")
    return out


def _zero_blocks(nbytes: int) -> bytes:
    """RLE blocks of ``nbytes`` zeros, the last one closing the frame (or an empty last block)."""
    if nbytes <= 0:
        return _LAST_EMPTY_BLOCK
    full, rest = divmod(nbytes, _MAX_BLOCK)
    sizes = [_MAX_BLOCK] * full + ([rest] if rest else [])
    return b"".join(
        ((k == len(sizes) - 1) | (_RLE_BLOCK << 1) | (size << 3)).to_bytes(3, "little") + b"\x00"
        for k, size in enumerate(sizes)
    )


def pad_to(values: np.ndarray, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """Zero-pad ``values`` to ``shape`` (the shard's padded inner shape); no copy when it already fits."""
    if values.shape == shape and values.dtype == dtype:
        return values
    if any(v > s for v, s in zip(values.shape, shape)) or values.ndim != len(shape):
        raise ValueError(f"array of shape {values.shape} does not fit the padded shape {shape}")
    out = np.zeros(shape, dtype=dtype)
    out[tuple(slice(0, s) for s in values.shape)] = values
    return out


def _shard_key(inner: tuple[int, ...]) -> str:
    return "/".join(["c", "0", *["0"] * len(inner)])


def group_metadata(group: ArrayGroup, n_samples: int, dims: Mapping[str, int], n_blocks: int = 0) -> dict[str, bytes]:
    """The zarr.json documents of the group and its arrays, as zarr itself writes them (cached: every noise
    setting of a shard has the same group, count and dims, and zarr takes ~10 ms to make them)."""
    items = tuple(sorted((k, int(v)) for k, v in dims.items()))
    return _group_metadata(group, int(n_samples), items, int(n_blocks))


@functools.lru_cache(maxsize=16)
def _group_metadata(group: ArrayGroup, n_samples: int, dims_items: tuple, n_blocks: int) -> dict[str, bytes]:
    dims = dict(dims_items)
    docs: dict[str, Any] = {}
    root = zarr.open_group(MemoryStore(docs), mode="w", zarr_format=3)
    attrs = {"group": group.name, "version": group.version, "dims": dict(dims), "n_samples": n_samples}
    if any(f.per == "block" for f in group.arrays):
        attrs["n_blocks"] = n_blocks
    root.attrs.update(attrs)
    for f in group.arrays:
        inner = resolve_shape(group, f.name, dims)
        n = max(n_blocks if f.per == "block" else n_samples, 1)
        root.create_array(
            f.name,
            shape=(n, *inner),
            chunks=(1, *inner),
            shards=(n, *inner),
            dtype=resolve_dtype(group, f.name, dims),
            compressors=ZstdCodec(level=ZSTD_LEVEL),
            fill_value=0,
            attributes={"columns": list(f.columns), "doc": f.doc},
        )
    return {key: buf.to_bytes() for key, buf in docs.items()}


class ArrayGroupWriter:
    """Encode a group's samples one by one (:meth:`add`), then write the zip (:meth:`finish`).

    Arrays declared ``per="block"`` have ``n_blocks`` chunks instead, added by :meth:`add_block`.
    Memory holds the compressed chunks of the shard, never its raw rasters.
    """

    def __init__(self, group: ArrayGroup, n_samples: int, dims: Mapping[str, int], n_blocks: int = 0) -> None:
        self.group = group
        self.n_samples = int(n_samples)
        self.n_blocks = int(n_blocks)
        self._per_block = tuple(f.name for f in group.arrays if f.per == "block")
        self.dims = {k: int(v) for k, v in dims.items()}
        # a leading dim missing from ``dims`` is *late*: known only once every sample is made (the label blocks,
        # counted after drawing); such arrays are encoded unpadded and padded to the shard's maximum at finish
        self._late: dict[str, str] = {}
        for f in group.arrays:
            missing = [d for d in f.dims if isinstance(d, str) and d not in self.dims]
            if missing and (missing != [f.dims[0]] or len(missing) != 1):
                raise ValueError(f"group {group.name}, array {f.name}: only a leading dim may be late, not {missing}")
            if missing:
                self._late[f.name] = missing[0]
        self._shapes = {f.name: resolve_shape(group, f.name, dims) for f in group.arrays if f.name not in self._late}
        self._dtypes = {f.name: resolve_dtype(group, f.name, dims) for f in group.arrays}
        self._rest = {name: resolve_shape(group, name, {**self.dims, sym: 0})[1:] for name, sym in self._late.items()}
        self._counts: dict[str, list[int]] = {name: [] for name in self._late}
        # one reused compression context: numcodecs makes a new one per call, ~20 µs more per small array
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        # late arrays' chunks are left as open frames (no content size, no last block) that finish() pads by
        # appending blocks of zeros, instead of decoding and re-encoding every chunk
        self._zstd_open = zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_content_size=False)
        self._chunks: dict[str, list[bytes | None]] = {f.name: [] for f in group.arrays}
        self._added = 0
        self._added_blocks = 0

    def dtype(self, name: str) -> np.dtype:
        return self._dtypes[name]

    def add(self, sample: Mapping[str, np.ndarray]) -> None:
        """Append one sample (each array zero-padded to the group's inner shape)."""
        if self._added >= self.n_samples:
            raise ValueError(f"group {self.group.name}: more than the declared {self.n_samples} samples")
        for name, chunks in self._chunks.items():
            if name in self._per_block:
                continue
            if name in self._late:
                data = np.ascontiguousarray(sample[name], dtype=self._dtypes[name])
                if data.shape[1:] != self._rest[name]:
                    raise ValueError(f"array {name}: inner shape {data.shape[1:]}, expected {self._rest[name]}")
                self._counts[name].append(int(data.shape[0]))
                chunks.append(_open_frame(self._zstd_open, data) if data.size else b"")
                continue
            data = pad_to(np.asarray(sample[name]), self._shapes[name], self._dtypes[name])
            chunks.append(self._zstd.compress(np.ascontiguousarray(data)))
        self._added += 1

    def add_block(self, block: Mapping[str, np.ndarray]) -> None:
        """Append one block of the ``per="block"`` arrays (zero-padded like a sample's)."""
        if self._added_blocks >= self.n_blocks:
            raise ValueError(f"group {self.group.name}: more than the declared {self.n_blocks} blocks")
        for name in self._per_block:
            data = pad_to(np.asarray(block[name]), self._shapes[name], self._dtypes[name])
            self._chunks[name].append(self._zstd.compress(np.ascontiguousarray(data)))
        self._added_blocks += 1

    def _pad_late(self) -> None:
        """Resolve the late dims (the shard's maximum, at least 1) and close every late chunk's frame with the
        zeros that pad it to that size. An empty sample's chunk is not written: its index entry says empty, which
        zarr and :meth:`ArrayGroupReader.read` read as zeros (a setting's identity diff is empty in most samples:
        a zstd frame of zeros was ~17 B of its ~45 B a sample)."""
        for name, sym in self._late.items():
            self.dims[sym] = max(self.dims.get(sym, 1), max(self._counts[name], default=1), 1)
        for name, sym in self._late.items():
            n = self.dims[sym]
            self._shapes[name] = (n, *self._rest[name])
            row = int(np.prod(self._rest[name], dtype=np.int64)) * self._dtypes[name].itemsize
            chunks = self._chunks[name]
            for i, count in enumerate(self._counts[name]):
                chunks[i] = chunks[i] + _zero_blocks((n - count) * row) if count else None

    def finish(self, path: str) -> None:
        """Write the zip to ``path`` (every declared sample must have been added)."""
        if self._added != self.n_samples:
            raise ValueError(f"group {self.group.name}: {self._added} samples added, {self.n_samples} declared")
        if self._added_blocks != self.n_blocks:
            raise ValueError(f"group {self.group.name}: {self._added_blocks} blocks added, {self.n_blocks} declared")
        self._pad_late()
        metadata = group_metadata(self.group, self.n_samples, self.dims, self.n_blocks)
        arrays: dict[str, dict] = {}
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, doc in metadata.items():
                zf.writestr(_member(key), doc)
            for name, chunks in self._chunks.items():
                key = f"{name}/{_shard_key(self._shapes[name])}"
                info = _member(key)
                n = max(self.n_blocks if name in self._per_block else self.n_samples, 1)
                zf.writestr(info, encode_shard(chunks, n))
                arrays[name] = {
                    "offset": info.header_offset + _LOCAL_HEADER + len(info.filename.encode()) + len(info.extra),
                    "size": info.file_size,
                    "dtype": self._dtypes[name].str,
                    "inner": list(self._shapes[name]),
                }
                if name in self._per_block:
                    arrays[name]["n"] = n
            zf.comment = json.dumps(
                {
                    "format": LAYOUT_FORMAT,
                    "version": LAYOUT_VERSION,
                    "group": self.group.name,
                    "group_version": self.group.version,
                    "n_samples": self.n_samples,
                    **({"n_blocks": self.n_blocks} if self._per_block else {}),
                    "dims": self.dims,
                    "arrays": arrays,
                },
                separators=(",", ":"),
            ).encode()
        self._chunks = {name: [] for name in self._chunks}
        self._counts = {name: [] for name in self._late}


_LOCAL = threading.local()
_STREAM_AT = 64 << 10  # bytes of output from which streaming into the caller's buffer beats decompress + copy


def decode_into(raw: bytes, out: memoryview | np.ndarray) -> int:
    """Decode one zstd frame into ``out`` (a writable C-contiguous buffer); returns the bytes it produced.

    Through one reused decompression context per thread: numcodecs makes a new one per call, which costs
    ~25-60 µs on each of a sample's small arrays (BENCHMARKS.md, loader breakdown); a large chunk is streamed
    straight into ``out`` (no intermediate copy: ~0.2 ms for an 11 × 512² label stack against ~0.36 ms).
    """
    dctx = getattr(_LOCAL, "dctx", None)
    if dctx is None:
        dctx = _LOCAL.dctx = zstandard.ZstdDecompressor()
    view = memoryview(out)
    if view.format != "B" or view.ndim != 1:
        view = view.cast("B") if view.nbytes else memoryview(bytearray())  # (cast refuses zero-size shapes)
    if view.nbytes < _STREAM_AT:
        data = dctx.decompress(raw, max_output_size=view.nbytes)
        view[: len(data)] = data
        return len(data)
    done = 0
    with dctx.stream_reader(raw) as reader:
        while done < view.nbytes:
            n = reader.readinto(view[done:])
            if n == 0:
                break
            done += n
        if done == view.nbytes and reader.read(1):
            return done + 1  # more data than the chunk's shape holds
    return done


def _member(key: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(key, date_time=(2020, 1, 1, 0, 0, 0))  # fixed: equal inputs give equal bytes
    info.compress_type = zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    return info


@dataclass(frozen=True)
class _ArrayLayout:
    offset: int  # where the array's shard member's data starts in the file
    size: int
    dtype: np.dtype
    inner: tuple[int, ...]
    n: int | None = None  # its chunks, where not one per sample (a per-block array)


@dataclass(frozen=True)
class GroupLayout:
    """Where each array's zarr shard lies in a group file (from the zip comment), parsed once per open."""

    n_samples: int
    dims: dict[str, int]
    attrs: dict
    arrays: dict[str, _ArrayLayout]


def parse_layout(entry: OpenFile) -> GroupLayout | None:
    """The layout recorded in a group file's zip comment (None: no such comment; read it through zarr)."""
    tail_len = min(entry.size, 4096)  # our comment is ~1-2 kB: one small read, a larger one only when needed
    tail = entry.pread(tail_len, entry.size - tail_len)
    at = tail.rfind(_EOCD)
    if (at < 0 or at + 22 + int.from_bytes(tail[at + 20 : at + 22], "little") != len(tail)) and tail_len < entry.size:
        tail_len = min(entry.size, 22 + 65_535)
        tail = entry.pread(tail_len, entry.size - tail_len)
        at = tail.rfind(_EOCD)
    if at < 0 or len(tail) < at + 22:
        raise CacheError(f"shard file '{entry.path}'", "not a zip file (no end-of-central-directory record)")
    comment_len = int.from_bytes(tail[at + 20 : at + 22], "little")
    if at + 22 + comment_len != len(tail):
        raise CacheError(f"shard file '{entry.path}'", "truncated or damaged (its zip end record is inconsistent)")
    try:
        doc = json.loads(tail[at + 22 : at + 22 + comment_len])
    except ValueError:
        return None
    if not isinstance(doc, dict) or doc.get("format") != LAYOUT_FORMAT or doc.get("version") != LAYOUT_VERSION:
        return None
    arrays = {
        name: _ArrayLayout(
            int(a["offset"]), int(a["size"]), np.dtype(a["dtype"]), tuple(a["inner"]), a.get("n") and int(a["n"])
        )
        for name, a in doc["arrays"].items()
    }
    for name, a in arrays.items():
        if a.offset + a.size > entry.size:
            raise CacheError(f"shard file '{entry.path}', array '{name}'", f"truncated ({entry.size} bytes)")
    attrs = {"group": doc["group"], "version": doc["group_version"], "dims": doc["dims"], "n_samples": doc["n_samples"]}
    if "n_blocks" in doc:
        attrs["n_blocks"] = doc["n_blocks"]
    return GroupLayout(int(doc["n_samples"]), dict(doc["dims"]), attrs, arrays)


class ArrayGroupReader:
    """Random access to one sample of a group file's arrays. Holds only the path (pickles into workers); the
    descriptor comes from the process's bounded open-file cache (:mod:`lyftprep.shards.files`). ``fetch``
    (a remote cache's :attr:`~lyftprep.catalog.Catalog.shard_fetch`) brings the file onto local disk whenever it
    is (re)opened. ``ranges`` (:attr:`~lyftprep.catalog.Catalog.shard_ranges`): while the file has no local copy,
    a sample is read as byte ranges of the remote object instead (its zip tail once, each array's shard index
    once, then one range per array a sample reads), never fetching the file: random access to a few samples."""

    def __init__(self, path: str, fetch: Callable[[str], None] | None = None, ranges: Callable | None = None) -> None:
        self.path = str(path)
        self.fetch = fetch
        self.ranges = ranges
        self._zarr: Any = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "fetch": self.fetch, "ranges": self.ranges}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state.get("fetch"), state.get("ranges"))

    @contextlib.contextmanager
    def _opened(self) -> Iterator[OpenFile]:
        """The file, pinned: its ranged reader while it has no local copy (``ranges``), else the local copy
        (fetched first from a remote cache)."""
        if self.ranges is not None and not os.path.exists(self.path):
            entry = ranged_files().get(self.path, parse_layout, self.ranges)
            if entry.parsed is not None:  # (a file without the layout comment is fetched and read through zarr)
                yield entry
                return
        with shard_files().open(self.path, parse_layout, self.fetch) as entry:
            yield entry

    @property
    def attrs(self) -> dict:
        with self._opened() as entry:
            if entry.parsed is not None:
                return entry.parsed.attrs
        return dict(self._zarr_group().attrs)

    def dtype(self, name: str) -> np.dtype:
        with self._opened() as entry:
            if entry.parsed is not None:
                return self._array_layout(entry.parsed, name).dtype
        return np.dtype(self._zarr_group()[name].dtype)

    def _array_layout(self, layout: GroupLayout, name: str) -> _ArrayLayout:
        try:
            return layout.arrays[name]
        except KeyError:
            raise CacheError(f"shard file '{self.path}'", f"has no array '{name}'") from None

    def read(self, name: str, sample: int, out: np.ndarray | None = None) -> np.ndarray:
        """Sample ``sample`` of array ``name``, decoded into ``out`` (C-contiguous, right shape and dtype) or a new
        writable array."""
        return self.read_many((name,), sample, {name: out} if out is not None else None)[name]

    def read_many(
        self, names: tuple[str, ...] | list[str], sample: int, out: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """Sample ``sample`` of several arrays (name → array), the file opened and pinned once for all of them: a
        loader reads ~10 small arrays a sample, and the open-file cache's lookup would otherwise be paid per
        array. ``out`` may give some of them a buffer (as :meth:`read`)."""
        sample = int(sample)
        out = out or {}
        try:
            with self._opened() as entry:
                if entry.parsed is None:
                    return {name: self._read_zarr(name, sample, out.get(name)) for name in names}
                return {name: self._read_fast(entry, name, sample, out.get(name)) for name in names}
        except FileNotFoundError:
            raise CacheError(f"shard file '{self.path}'", "missing (rerun `lyftprep build`)") from None

    def read_chunks(self, names: tuple[str, ...] | list[str], first: int, n: int) -> dict[str, list[np.ndarray]]:
        """Chunks ``first`` … ``first + n − 1`` of several arrays (name → list of arrays): per array one read of
        their index entries and one of their bytes (the writer appends a shard's chunks in order, so consecutive
        chunks lie together), not two reads per chunk — a reader's consecutive trajectory blocks."""
        first, n = int(first), int(n)
        try:
            with self._opened() as entry:
                if entry.parsed is None:
                    return {name: [self._read_zarr(name, c, None) for c in range(first, first + n)] for name in names}
                return {name: self._read_span(entry, name, first, n) for name in names}
        except FileNotFoundError:
            raise CacheError(f"shard file '{self.path}'", "missing (rerun `lyftprep build`)") from None

    def _index_entries(self, entry: OpenFile, name: str, first: int, n: int) -> tuple[_ArrayLayout, bytes, int]:
        """The array's layout, the raw (offset, nbytes) index entries of its chunks ``first`` … ``first + n − 1``
        (the whole index checked against its crc32c once per open file) and the size of its chunk data."""
        layout: GroupLayout = entry.parsed
        a = layout.arrays.get(name)
        if a is None:
            a = self._array_layout(layout, name)  # raises, naming the array
        total = a.n or layout.n_samples or 1
        if n < 1 or not (0 <= first and first + n <= total):
            what = "block" if a.n else "sample"
            raise IndexError(f"{what} {first if n == 1 else f'{first}-{first + n - 1}'} of a shard of {total}")
        index_at = a.offset + a.size - 4 - 16 * total
        if name not in entry.checked:  # once per open file: the whole index against its crc32c
            raw = read_exact(entry, 16 * total + 4, index_at, f"array '{name}' shard index")
            if crc32c_value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                raise CacheError(f"shard file '{self.path}', array '{name}'", "index checksum mismatch (corrupt file)")
            entry.checked.add(name)
            if isinstance(entry, RangedFile):
                entry.indices[name] = raw
        kept = entry.indices.get(name) if isinstance(entry, RangedFile) else None
        if kept is not None:
            raw = kept[16 * first : 16 * (first + n)]
        else:
            raw = read_exact(entry, 16 * n, index_at + 16 * first, f"array '{name}' index entry")
        return a, raw, a.size - 16 * total - 4

    def _decode(self, name: str, chunk: int, raw: bytes | memoryview, out: np.ndarray) -> np.ndarray:
        try:
            got = decode_into(raw, out)
        except zstandard.ZstdError as exc:
            raise CacheError(f"shard file '{self.path}', array '{name}'", f"undecodable chunk {chunk}: {exc}") from exc
        if got != out.nbytes:
            raise CacheError(
                f"shard file '{self.path}', array '{name}'", f"chunk {chunk} decodes to {got} bytes, not {out.nbytes}"
            )
        return out

    def _read_fast(self, entry: OpenFile, name: str, sample: int, out: np.ndarray | None) -> np.ndarray:
        a, raw, data_size = self._index_entries(entry, name, sample, 1)
        if out is None:
            out = np.empty(a.inner, dtype=a.dtype)
        elif out.shape != a.inner or out.dtype != a.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous {a.dtype} array of shape {a.inner}")
        offset, nbytes = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:], "little")
        if offset == _EMPTY_CHUNK:
            out.fill(0)
            return out
        if offset + nbytes > data_size:
            raise CacheError(f"shard file '{self.path}', array '{name}'", f"chunk {sample} lies outside its shard")
        raw = read_exact(entry, nbytes, a.offset + offset, f"array '{name}' chunk {sample}")
        return self._decode(name, sample, raw, out)

    def _read_span(self, entry: OpenFile, name: str, first: int, n: int) -> list[np.ndarray]:
        a, raw, data_size = self._index_entries(entry, name, first, n)
        index = [(int.from_bytes(raw[k : k + 8], "little"), int.from_bytes(raw[k + 8 : k + 16], "little"))
                 for k in range(0, 16 * n, 16)]  # fmt: skip
        written = [(offset, nbytes) for offset, nbytes in index if offset != _EMPTY_CHUNK]
        out = [np.zeros(a.inner, dtype=a.dtype) if offset == _EMPTY_CHUNK else np.empty(a.inner, dtype=a.dtype)
               for offset, _ in index]  # fmt: skip
        if not written:
            return out
        lo, hi = min(o for o, _ in written), max(o + b for o, b in written)
        for k, (offset, nbytes) in enumerate(index):
            if offset != _EMPTY_CHUNK and offset + nbytes > data_size:
                where = f"shard file '{self.path}', array '{name}'"
                raise CacheError(where, f"chunk {first + k} lies outside its shard")
        if hi - lo > 2 * sum(b for _, b in written):  # not lying together (another writer): chunk by chunk
            return [self._read_fast(entry, name, first + k, o) for k, o in enumerate(out)]
        span = memoryview(read_exact(entry, hi - lo, a.offset + lo, f"array '{name}' chunks {first}-{first + n - 1}"))
        for k, (offset, nbytes) in enumerate(index):
            if offset != _EMPTY_CHUNK:
                self._decode(name, first + k, span[offset - lo : offset - lo + nbytes], out[k])
        return out

    def _zarr_group(self) -> Any:
        if self._zarr is None:
            from zarr.storage import ZipStore

            self._zarr = zarr.open_group(ZipStore(self.path, mode="r"), mode="r")
        return self._zarr

    def _read_zarr(self, name: str, sample: int, out: np.ndarray | None) -> np.ndarray:
        data = np.asarray(self._zarr_group()[name][int(sample)])
        if out is None:
            return data.copy()
        out[...] = data
        return out

    def close(self) -> None:
        shard_files().forget(self.path)
        ranged_files().forget(self.path)
        self._zarr = None
