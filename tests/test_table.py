"""Tables for people: plain and aligned (no polars repr), sizes in human units."""

from __future__ import annotations

import polars as pl

from lyftprep.cli.table import format_table, human_bytes


def test_human_bytes():
    assert [human_bytes(n) for n in (None, 0, 999, 23_400, 736_644, 999_960, 1_234_000_000)] == [
        "",
        "0 B",
        "999 B",
        "23.4 kB",
        "737 kB",
        "1.0 MB",
        "1.2 GB",
    ]


def test_a_plain_aligned_table():
    df = pl.DataFrame({"name": ["none", "idswitch-p0.02-N"], "built": [True, False], "n": [7, 1234], "v": [0.5, 12.25]})
    assert format_table(df).splitlines() == [
        "name              built     n      v",
        "none              yes       7   0.50",
        "idswitch-p0.02-N  no     1234  12.25",
    ]


def test_limits_say_what_is_left_out():
    df = pl.DataFrame({f"c{i}": list(range(5)) for i in range(4)})
    lines = format_table(df, max_rows=2, max_cols=3).splitlines()
    assert lines[0].split() == ["c0", "c1", "c2"] and len(lines) == 4
    assert lines[-1] == "(3 more row(s); 1 more column(s): c3: --format csv gives them all, --columns chooses)"
