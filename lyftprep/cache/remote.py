"""A cache root on an object store (any fsspec URL): the :class:`~lyftprep.cache.fs.CacheFS` interface over fsspec.

How it differs from a local cache:

* **writing**: a file is staged on local disk and uploaded under its final name (a PUT is atomic: the object is
  whole or absent), so no rename is needed; the manifest's PUT, last, is the commit point. The ledger, which
  an object store cannot append to, is read, extended and rewritten by the driver (under the lock).
* **reading**: :meth:`RemoteCacheFS.local` fetches whole files into the machine's local disk cache
  (:class:`~lyftprep.cache.mirror.LocalMirror`) and checks each (size and sha256) before it is renamed into
  place, against the record the source's index gave for it (a shard file a reader fetches: no manifest read) or
  else the manifest that names it; a copy that does not match the index's record is checked against its
  manifest read anew (a rebuild since). Readers then read local files. ``read_bytes`` / ``read_json``
  (manifests, index.json, BUILD.json) always go to the store.
* **listing**: by prefix, with fsspec's listing cache off (other processes write the same bucket).
* **the lock**: lock objects with conditional puts (:mod:`lyftprep.cache.objlock`).

Credentials and endpoint come from ``storage_options`` or the environment (``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID``, …). Given options also become the process's fsspec defaults for the URL's protocol, so
the inputs the cache holds (the embedded synthetic store, read by zarr, and its map) open with them too.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.manifest import folder_is_current, read_folder_manifest, read_manifest, write_local
from lyftprep.cache.mirror import LocalMirror, pid_alive
from lyftprep.cache.options import StorageOptions
from lyftprep.cache.paths import sha256_path
from lyftprep.errors import CacheError

STAGING_PREFIX = "lyftprep-staging-"
BLOCK = 8 * 2**20
MANIFESTS_KEPT = 4096  # shard manifests remembered per process (~1-2 kB each)


_INSTALLED: dict[str, dict[str, Any]] = {}  # protocol -> the options this module last put into fsspec's config


def _apply_defaults(protocol: str, options: StorageOptions) -> None:
    """Make ``options`` fsspec's defaults for ``protocol`` in this process (what zarr's readers of a store in the
    bucket use), replacing those an earlier cache installed: the latest cache's endpoint and credentials win, never
    a stale one (a process that opens caches with other options one after the other). Options a user set in
    fsspec's own config are left alone."""
    import fsspec.config

    conf = fsspec.config.conf.setdefault(protocol, {})
    for k, v in _INSTALLED.pop(protocol, {}).items():
        if k in conf and conf[k] == v:
            del conf[k]
    installed = {}
    for k, v in options.items():
        if k not in conf:
            conf[k] = installed[k] = v
    _INSTALLED[protocol] = installed


class RemoteCacheFS(CacheFS):
    """A cache root at an fsspec URL, e.g. ``s3://bucket/prefix``."""

    is_remote = True

    def __init__(
        self,
        url: str,
        storage_options: Mapping[str, Any] | None = None,
        local_cache: str | None = None,
        local_cache_bytes: int | None = None,
    ) -> None:
        self.root = url.rstrip("/")
        self.protocol = self.root.split("://", 1)[0]
        self.storage_options = StorageOptions(storage_options)
        self.mirror = LocalMirror(local_cache, local_cache_bytes)
        self._fs: Any = None
        self._base = ""
        self._pid = 0
        self._staging: str | None = None
        self._manifests = _Recent(MANIFESTS_KEPT)
        self._known: dict[str, dict] = {}  # key -> {"bytes", "sha256"} from an index (know_files); travels to workers
        if self.storage_options:
            _apply_defaults(self.protocol, self.storage_options)

    def __repr__(self) -> str:
        return f"RemoteCacheFS({self.root!r})"

    def __getstate__(self) -> dict:
        skip = ("_fs", "_staging", "_manifests")
        return {k: v for k, v in self.__dict__.items() if k not in skip} | {"_fs": None, "_pid": 0}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._staging = None
        self._manifests = _Recent(MANIFESTS_KEPT)
        if self.storage_options:
            _apply_defaults(self.protocol, self.storage_options)

    @property
    def fs(self):
        """This process's fsspec filesystem (made lazily, anew after a fork: their event loops don't survive)."""
        if self._fs is None or self._pid != os.getpid():
            from fsspec.core import url_to_fs

            self._fs, self._base = url_to_fs(
                self.root, skip_instance_cache=True, use_listings_cache=False, **self.storage_options.as_kwargs()
            )
            self._base = self._base.rstrip("/")
            self._pid = os.getpid()
        return self._fs

    def connect(self) -> None:
        """Make this process's filesystem and its client now, as its first request would (s3fs: the aiobotocore
        client, whose service model takes most of a second of CPU to load), so no fetch that a batch waits for
        pays for it."""
        connect = getattr(self.fs, "connect", None)  # s3fs's; other fsspec filesystems connect on first use
        if callable(connect):
            connect()

    def full(self, key: str) -> str:
        """The filesystem path (no protocol) of ``key``."""
        self.fs  # noqa: B018 (sets _base)
        return f"{self._base}/{key}" if key else self._base

    def path(self, key: str) -> str:
        return f"{self.root}/{key}" if key else self.root

    # ---- writing ------------------------------------------------------------------------------------------
    def _staging_dir(self) -> str:
        if self._staging is None or not os.path.isdir(self._staging):
            self._staging = tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-")
        return self._staging

    def staging_path(self, key: str) -> str:
        return os.path.join(self._staging_dir(), f"{uuid.uuid4().hex[:10]}-{key.rsplit('/', 1)[-1]}")

    def commit(self, staging: str, key: str) -> None:
        try:
            self.fs.put_file(staging, self.full(key))
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.remove(staging)

    def write_bytes(self, key: str, data: bytes) -> None:
        self.fs.pipe_file(self.full(key), data)

    def create(self, key: str, data: bytes) -> bool:
        """Create ``key`` only if it does not exist (a conditional put); False when it exists. Raises
        NotImplementedError where the storage has no such write."""
        try:
            self.fs.pipe_file(self.full(key), data, mode="create")
        except FileExistsError:
            return False
        except TypeError as exc:  # an fsspec implementation without ``mode``
            raise NotImplementedError(str(exc)) from None
        return True

    def append_line(self, key: str, line: str) -> None:
        self.before_publish()
        old = self.read_bytes(key) or b""
        self.write_bytes(key, old + (line.rstrip("\n") + "\n").encode())

    def staging_folder(self, prefix: str) -> str:
        return tempfile.mkdtemp(prefix="folder-", dir=self._staging_dir())

    def publish_folder(self, staged: str, prefix: str) -> None:
        """Upload every file, then the folder's MANIFEST.json; then remove what only the previous one named."""
        try:
            self.before_publish()
            manifest = read_folder_manifest(staged)
            if manifest is None:
                raise CacheError(f"staged folder '{staged}'", f"no readable {layout.FOLDER_MANIFEST}: not published")
            previous = read_manifest(self, f"{prefix}/{layout.FOLDER_MANIFEST}") or {}
            names = sorted(manifest["files"])
            if names:
                self.fs.put(
                    [os.path.join(staged, *n.split("/")) for n in names], [self.full(f"{prefix}/{n}") for n in names]
                )
            manifest_key = f"{prefix}/{layout.FOLDER_MANIFEST}"
            self.fs.put_file(os.path.join(staged, layout.FOLDER_MANIFEST), self.full(manifest_key))
            for name in set(previous.get("files", {})) - set(names):
                self.delete(f"{prefix}/{name}")
        finally:
            shutil.rmtree(staged, ignore_errors=True)

    # ---- reading ------------------------------------------------------------------------------------------
    def read_bytes(self, key: str) -> bytes | None:
        try:
            return self.fs.cat_file(self.full(key), **self._whole_object)
        except (FileNotFoundError, IsADirectoryError):
            return None

    @property
    def _whole_object(self) -> dict:
        """s3fs asks an object's size (a HEAD) before every whole-object GET, to split a large one into concurrent
        ranged GETs; what is read whole here is JSON (manifests, index.json, BUILD.json): one GET, not two."""
        return {"max_concurrency": 1} if self.protocol in ("s3", "s3a") and hasattr(self.fs, "max_concurrency") else {}

    def exists(self, key: str) -> bool:
        return self.size(key) is not None

    def size(self, key: str) -> int | None:
        try:
            info = self.fs.info(self.full(key))
        except FileNotFoundError:
            return None
        return int(info["size"]) if info.get("type") == "file" else None

    def sha256(self, key: str, size: int | None = None) -> str | None:
        """Streamed in ranged GETs of 8 MiB (one GET for a small object; ``size``, when known, saves a HEAD)."""
        h = hashlib.sha256()
        path = self.full(key)
        try:
            if size is None:
                size = self.size(key)
                if size is None:
                    return None
            for start in range(0, max(size, 1), BLOCK):
                h.update(self.fs.cat_file(path, start=start, end=min(start + BLOCK, size)) if size else b"")
        except (FileNotFoundError, IsADirectoryError):
            return None
        return h.hexdigest()

    def _ls(self, prefix: str) -> list[dict]:
        try:
            return self.fs.ls(self.full(prefix), detail=True)
        except (FileNotFoundError, NotADirectoryError):
            return []

    def listdir(self, prefix: str) -> dict[str, int]:
        entries = self._ls(prefix)
        return {e["name"].rstrip("/").rsplit("/", 1)[-1]: int(e["size"]) for e in entries if e["type"] == "file"}

    def subfolders(self, prefix: str) -> list[str]:
        return sorted(e["name"].rstrip("/").rsplit("/", 1)[-1] for e in self._ls(prefix) if e["type"] == "directory")

    def walk(self, prefix: str = "") -> Iterator[tuple[str, int]]:
        try:
            found = self.fs.find(self.full(prefix), detail=True)
        except FileNotFoundError:
            return
        base = self.full("") + "/"
        for name, info in sorted(found.items()):
            if info.get("type") == "file" and name.startswith(base):
                yield name[len(base) :], int(info["size"])

    # ---- local copies ---------------------------------------------------------------------------------------
    def reader_path(self, key: str) -> str:
        return os.path.join(self.mirror.folder(self.root), *key.split("/"))

    @property
    def reader_fetch(self) -> Callable[[str], None]:
        return self.fetch_reader_path

    @property
    def reader_ranges(self) -> Callable[[str], tuple[int, Callable[[int, int], bytes]]]:
        return self.reader_range

    def reader_range(self, path: str) -> tuple[int, Callable[[int, int], bytes]]:
        """(size, ``read(start, end)``) of a :meth:`reader_path`'s object, read by ranged GETs where it lies. The
        size is its manifest's; what the reads return is checked by the reader (the zip tail's consistency, each
        shard index's crc32c, each chunk's decoded size), not against the file's sha256, which needs all of it."""
        key = os.path.relpath(path, self.mirror.folder(self.root)).replace(os.sep, "/")
        size = int(self._listed(key)["bytes"])
        full, where = self.full(key), self.path(key)

        def read(start: int, end: int) -> bytes:
            try:
                data = self.fs.cat_file(full, start=start, end=end)
            except FileNotFoundError:
                raise CacheError(
                    f"cache object '{where}'", "missing although its manifest names it; run `lyftprep verify`"
                ) from None
            if len(data) != end - start:
                raise CacheError(f"cache object '{where}'", f"shorter than its manifest's {size:,} bytes")
            return data

        return size, read

    def fetch_reader_path(self, path: str) -> None:
        """Bring a :meth:`reader_path` onto local disk (what shard readers call before opening it)."""
        folder = self.mirror.folder(self.root)
        self.local(os.path.relpath(path, folder).replace(os.sep, "/"))

    def learn_reader_path(self, path: str) -> None:
        """Read the manifest record of a :meth:`reader_path` ahead of its fetch (what a prefetch does for the
        shards after the ones it fetches: their fetches then take one request); nothing when an index gave it."""
        self._listed(os.path.relpath(path, self.mirror.folder(self.root)).replace(os.sep, "/"))

    def know_files(self, records: Mapping[str, dict]) -> None:
        self._known.update(records)

    def _listed(self, key: str, fresh: bool = False) -> dict:
        """The record (bytes, sha256) of ``key``: what a local copy must match. The index's record when it gave
        one (:meth:`know_files`: no request); else its manifest's, read once per process (both files of a shard,
        and every refetch, share it), anew when ``fresh`` or when it does not name ``key``."""
        known = None if fresh else self._known.get(key)
        if known is not None:
            return known
        manifest_key, name = layout.manifest_of(key)
        m = None if fresh else self._manifests.get(manifest_key)
        if m is None or name not in m["files"]:
            m = read_manifest(self, manifest_key)
            if m is not None:
                self._manifests.put(manifest_key, m)
        info = None if m is None else m["files"].get(name)
        if info is None:
            raise CacheError(
                f"cache object '{self.path(key)}'",
                f"not named by its manifest '{self.path(manifest_key)}' (an unfinished or replaced output): rerun "
                "`lyftprep build`",
            )
        return info

    def _download(self, key: str, info: dict) -> Callable[[str], None]:
        def download(tmp: str) -> None:
            try:
                self.fs.get_file(self.full(key), tmp)
            except FileNotFoundError:
                raise CacheError(
                    f"cache object '{self.path(key)}'", "missing although its manifest names it; run `lyftprep verify`"
                ) from None
            _check_copy(self.path(key), tmp, info)

        return download

    def local(self, key: str) -> str:
        path = self.reader_path(key)
        if self.mirror.touch(path):
            return path
        with self.mirror.locked_path(path):  # another's download of it in flight: wait for it, ask nothing
            if self.mirror.touch(path):
                return path
        evictable = layout.is_shard_part(key)
        info = self._listed(key)
        try:
            return self.mirror.get(path, self._download(key, info), evictable=evictable, size=info["bytes"])
        except CacheError:  # the object differs from the record (index or manifest read earlier): replaced since?
            fresh = self._listed(key, fresh=True)  # its manifest, read now, decides
            if fresh == info:
                raise
            self._known.pop(key, None)  # a rebuild since the index was read: the manifest's record from now on
            return self.mirror.get(path, self._download(key, fresh), evictable=evictable, size=fresh["bytes"])

    def local_folder(self, prefix: str) -> str:
        """Every file of the folder output at ``prefix`` (a map raster), fetched once and checked against its
        MANIFEST.json, which is written last locally too (a local copy is complete exactly when it has one)."""
        final = self.reader_path(prefix)
        manifest = read_manifest(self, f"{prefix}/{layout.FOLDER_MANIFEST}")
        if manifest is None:
            raise CacheError(f"cache folder '{self.path(prefix)}'", "missing or incomplete: rerun `lyftprep build`")
        if folder_is_current(final, manifest["fingerprint"]):
            self.mirror.touch(os.path.join(final, layout.FOLDER_MANIFEST))
            return final
        with self.mirror.locked_path(final):
            if not folder_is_current(final, manifest["fingerprint"]):
                self._fetch_folder(prefix, final, manifest)
        return final

    def _fetch_folder(self, prefix: str, final: str, manifest: dict) -> None:
        files = manifest["files"]
        todo = [n for n, info in sorted(files.items()) if _local_size(os.path.join(final, n)) != info["bytes"]]
        tmps = [self.mirror.temp_path(os.path.join(final, *n.split("/"))) for n in todo]
        try:
            if todo:
                self.fs.get([self.full(f"{prefix}/{n}") for n in todo], tmps)
            for name, tmp in zip(todo, tmps):
                _check_copy(self.path(f"{prefix}/{name}"), tmp, files[name])
                os.replace(tmp, os.path.join(final, *name.split("/")))
        finally:
            for tmp in tmps:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(tmp)
        tmp = self.mirror.temp_path(os.path.join(final, layout.FOLDER_MANIFEST))
        write_local(tmp, manifest)
        os.replace(tmp, os.path.join(final, layout.FOLDER_MANIFEST))

    # ---- removing -----------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self.full(key))

    def delete_tree(self, prefix: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(self.full(prefix), recursive=True)

    def remove_staging_leftovers(self) -> int:
        """Local staging folders of this machine's writers that died (their pid is gone)."""
        n = 0
        base = tempfile.gettempdir()
        with contextlib.suppress(FileNotFoundError):
            for name in os.listdir(base):
                if not name.startswith(STAGING_PREFIX):
                    continue
                pid = name[len(STAGING_PREFIX) :].split("-", 1)[0]
                if pid.isdigit() and not pid_alive(int(pid)):
                    shutil.rmtree(os.path.join(base, name), ignore_errors=True)
                    n += 1
        return n

    def lock(self, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True):
        from lyftprep.cache.objlock import object_lock

        return object_lock(self, log, timeout_s, wait)


def _local_size(path: str) -> int | None:
    try:
        return os.stat(path).st_size
    except FileNotFoundError:
        return None


def _check_copy(where: str, tmp: str, info: dict) -> None:
    """A downloaded file must be what its manifest recorded (else nothing is kept: the caller removes ``tmp``)."""
    size = os.path.getsize(tmp)
    if size != info["bytes"]:
        raise CacheError(f"cache object '{where}'", f"size {size} != manifest {info['bytes']}; run `lyftprep verify`")
    if sha256_path(tmp) != info["sha256"]:
        raise CacheError(f"cache object '{where}'", "sha256 differs from its manifest (corrupt); run `lyftprep verify`")


class _Recent:
    """A bounded, thread-safe map of the latest ``limit`` entries (prefetch threads and readers share it)."""

    def __init__(self, limit: int) -> None:
        self.limit, self._items, self._lock = limit, OrderedDict(), threading.Lock()

    def get(self, key: str) -> Any:
        with self._lock:
            return self._items.get(key)

    def put(self, key: str, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.limit:
                self._items.popitem(last=False)
