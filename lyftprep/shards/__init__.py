"""Shard I/O: per-sample tensor groups (zarr 3, sharded), Parquet tables, manifests and atomic publishing."""
