"""The cache as storage: where each output lives (``layout``), how it is written so that a killed build never
leaves anything that looks complete (``fs`` + ``manifest``: data first, the manifest naming it last), and the
build's exclusive lock (``lock``). Every writer and reader of the cache goes through here.

A cache root is a local or shared-filesystem folder (``fs.LocalCacheFS``) or any fsspec URL (``remote``: an
object store, with ``objlock`` for its lock, ``mirror`` for the readers' size-bounded local copies and
``prefetch`` to fetch them ahead of a sampler); ``storage.open_cache_fs`` picks, ``paths`` reads and hashes
local paths and URLs alike, and ``options`` holds the storage options (credentials) that are never shown or
written. Imports go one way: storage → remote → fs → manifest / folder → paths / layout (``manifest`` owns the
manifests' one format and names the storage it needs as a protocol; ``tests/test_import_graph.py`` checks that no
module of lyftprep imports itself through others).
"""
