"""Render the field tables of ``schemas/README.md`` from the declarations (a test keeps them in sync).

python -m lyftprep.schemas.doc            # print the generated section
python -m lyftprep.schemas.doc --write    # rewrite it in schemas/README.md
"""

from __future__ import annotations

import sys
from pathlib import Path

from lyftprep.schemas.shards import ARRAY_GROUPS, TABLES

GROUP_FILES = {
    "static": "<shard>.<fp>.features.zarr.zip",
    "identity": "<shard>.<fp>.identity.zarr.zip",
    "detections": "<shard>.<fp>.identity.zarr.zip of a detection-noise setting",
}

BEGIN = "<!-- BEGIN GENERATED FIELD TABLES (python -m lyftprep.schemas.doc --write) -->"
END = "<!-- END GENERATED FIELD TABLES -->"


def generated_section() -> str:
    out = [BEGIN, ""]
    for g in ARRAY_GROUPS.values():
        out += [
            f"### `{g.name}` group (`{GROUP_FILES[g.name]}`) — version {g.version}: {g.doc}",
            "",
            "Shape per array: `(n_samples, *dims)`: one zstd chunk per sample, one zarr shard per array, the whole "
            "group in one zip"
            + (
                "; arrays marked *per block* are `(n_blocks, *dims)`, one chunk per trajectory block."
                if any(f.per == "block" for f in g.arrays)
                else "."
            ),
            "",
            "| array | dtype | dims per sample | columns | meaning |",
            "|---|---|---|---|---|",
        ]
        for f in g.arrays:
            dtype = "uint8 (uint16 when a shard has > 255 slots)" if f.dtype == "label" else f.dtype
            dims = ", ".join(str(d) for d in f.dims)
            dims = f"*per block* ({dims})" if f.per == "block" else f"({dims})"
            cols = ", ".join(f.columns) if f.columns else ""
            out.append(f"| `{f.name}` | {dtype} | {dims} | {cols} | {f.doc} |")
        out.append("")
    for t in TABLES.values():
        out += [
            f"### `{t.name}` (Parquet, zstd) — version {t.version}: {t.doc}",
            "",
            "| column | dtype | meaning |",
            "|---|---|---|",
        ]
        for c in t.columns:
            out.append(f"| `{c.name}` | {c.dtype}{' (nullable)' if c.nullable else ''} | {c.doc} |")
        out.append("")
    out.append(END)
    return "\n".join(out)


def readme_path() -> Path:
    return Path(__file__).with_name("README.md")


def current_section(text: str) -> str:
    return text[text.index(BEGIN) : text.index(END) + len(END)]


if __name__ == "__main__":
    section = generated_section()
    if "--write" in sys.argv:
        path = readme_path()
        text = path.read_text()
        path.write_text(text.replace(current_section(text), section))
    else:
        print(section)
