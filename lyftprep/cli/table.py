"""Tables for people (plain, aligned, human units) and for machines (CSV, Parquet), shared by the commands.

polars' ``repr`` is a debugging view (shape line, dtype row, box borders); the terminal gets a plain table: a
header, columns separated by two spaces, numbers right-aligned, booleans as yes/no, sizes as "23.4 MB".
"""

from __future__ import annotations

import sys

import polars as pl

from lyftprep.errors import CatalogError

FORMATS = ("table", "csv", "parquet")
_UNITS = ("B", "kB", "MB", "GB", "TB")


def human_bytes(n: int | float | None) -> str:
    """Decimal units as the README uses them: 23.4 kB, 234 kB, 1.2 GB ('' for None)."""
    if n is None:
        return ""
    value, unit = float(n), 0
    while abs(value) >= 999.95 and unit < len(_UNITS) - 1:
        value /= 1000
        unit += 1
    if unit == 0:
        return f"{int(value)} B"
    return f"{value:.0f} {_UNITS[unit]}" if value >= 100 else f"{value:.1f} {_UNITS[unit]}"


def _decimals(values: list) -> int:
    """The fewest decimals (at most 3) that show a float column as it is to 3 decimals: a percentage rounded to
    one decimal prints as 12.5, a speed as 3.457."""
    finite = [v for v in values if v is not None and v == v and abs(v) != float("inf")]
    return next((d for d in range(3) if all(round(v, d) == round(v, 3) for v in finite)), 3)


def _cell(value: object, decimals: int) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{decimals}f}"
    return str(value)


def format_table(df: pl.DataFrame, max_rows: int | None = None, max_cols: int | None = None) -> str:
    """``df`` as a plain aligned table; with limits, a last line says what was left out and how to see it."""
    shown = df.head(max_rows) if max_rows is not None else df
    cols = shown.columns[:max_cols] if max_cols is not None else shown.columns
    numeric = {c for c in cols if shown.schema[c].is_numeric()}
    decimals = [_decimals(shown[c].to_list()) if shown.schema[c].is_float() else 0 for c in cols]
    cells = [[_cell(v, d) for v, d in zip(row, decimals)] for row in shown.select(cols).iter_rows()]
    widths = [max([len(c), *(len(r[i]) for r in cells)]) for i, c in enumerate(cols)]

    def line(values: list[str]) -> str:
        parts = [v.rjust(w) if c in numeric else v.ljust(w) for c, v, w in zip(cols, values, widths)]
        return "  ".join(parts).rstrip()

    lines = [line(list(cols)), *(line(r) for r in cells)]
    left = [f"{df.height - shown.height} more row(s)"] if shown.height < df.height else []
    if len(cols) < len(df.columns):
        left.append(f"{len(df.columns) - len(cols)} more column(s): {', '.join(df.columns[len(cols) :])}")
    if left:
        lines.append(f"({'; '.join(left)}: --format csv gives them all, --columns chooses)")
    return "\n".join(lines)


def write_frame(df: pl.DataFrame, fmt: str, out: str | None, table: str | None = None) -> None:
    """Print or write ``df``: ``table`` (the terminal text, default :func:`format_table`), ``csv`` (stdout or
    ``out``) or ``parquet`` (needs ``out``)."""
    if fmt == "parquet":
        if not out:
            raise CatalogError("option --format parquet", "needs --out FILE (Parquet is not printed)")
        df.write_parquet(out)
        print(f"{df.height} rows → {out}")
    elif fmt == "csv":
        if out:
            df.write_csv(out)
            print(f"{df.height} rows → {out}")
        else:
            sys.stdout.write(df.write_csv())
    else:
        print(table if table is not None else format_table(df))
