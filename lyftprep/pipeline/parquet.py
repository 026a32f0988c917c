"""How every Parquet table lyftprep writes is encoded: one writer for the shards' tables and the indices.

Each table's in-order integer columns (``Table.delta_columns``: ids, rows, frames, timestamps, counts that run in
order or in small steps) are written DELTA_BINARY_PACKED, a few bits a row where dictionary + zstd took one to two
bytes; float columns BYTE_STREAM_SPLIT (their bytes regrouped by significance, so zstd finds the shared exponents:
30 % fewer bytes than plain, 40 % fewer than the dictionary pages pyarrow tries first and abandons on random
floats); strings and flags dictionary-encoded; the other integers (ids, small counts) plain, which zstd packs better
than their dictionary indices (the dataset track ids: 19.3 kB dictionary-encoded, 6.5 kB plain, on the real scene);
zstd at level 9 (written once, read many times; zstd decodes as fast at any level). Statistics on every column, for
the catalog's predicate push-down. Any Parquet reader reads the result (measured on the real scene's agent index:
160 kB → 108 kB).
"""

from __future__ import annotations

from collections.abc import Iterable

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from lyftprep.schemas.shards import Table

ZSTD_LEVEL = 9


def _options(schema: pa.Schema, table: Table) -> dict:
    delta = [c for c in table.delta_columns if c in schema.names]
    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    labels = [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_boolean(f.type)]
    return {
        "compression": "zstd",
        "compression_level": ZSTD_LEVEL,
        "use_dictionary": [c for c in labels if c not in delta],
        "column_encoding": dict.fromkeys(delta, "DELTA_BINARY_PACKED") | dict.fromkeys(floats, "BYTE_STREAM_SPLIT"),
        "write_statistics": True,
    }


def write_table(df: pl.DataFrame, path: str, table: Table) -> None:
    """``df`` (``table``'s rows) as one Parquet file."""
    arrow = df.to_arrow()
    pq.write_table(arrow, path, **_options(arrow.schema, table))


def stream_tables(path: str, frames: Iterable[pl.DataFrame], table: Table) -> int:
    """Frames one after another into one Parquet file, one row group each (the driver holds one at a time);
    returns the row count."""
    writer = None
    rows = 0
    try:
        for df in frames:
            arrow = df.to_arrow()
            if writer is None:
                writer = pq.ParquetWriter(path, arrow.schema, **_options(arrow.schema, table))
            writer.write_table(arrow, row_group_size=max(arrow.num_rows, 1))
            rows += arrow.num_rows
    finally:
        if writer is not None:
            writer.close()
    return rows
