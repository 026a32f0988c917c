"""The study's report as one self-contained HTML page: the same sections as the Markdown report
(:class:`lyftprep.torch.report.Section`), each table an HTML table and each figure a PNG embedded as base64, with
the style inline, so that the page opens from a file in any browser with no server and nothing fetched.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence

import polars as pl

from lyftprep.torch.report import Section

STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.8em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.8em; margin: 0.6em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #f0f0f0; } td:first-child, th:first-child { text-align: left; }
figure { margin: 0.8em 0; } img { max-width: 100%; }
"""


def _cell(v, floats: int) -> str:
    if isinstance(v, float):
        return "–" if v != v else f"{v:.{floats}f}"
    return "–" if v is None else html.escape(str(v))


def table_html(df: pl.DataFrame, floats: int = 3) -> str:
    """A frame as an HTML table (numbers to ``floats`` decimals, like the Markdown tables)."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in df.columns)
    body = "\n".join("<tr>" + "".join(f"<td>{_cell(v, floats)}</td>" for v in row) + "</tr>" for row in df.iter_rows())
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table>"


def figure_html(path: str) -> str:
    """A PNG file embedded as a data URI (its file name as the caption)."""
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode("ascii")
    name = html.escape(path.replace("\\", "/").rsplit("/", 1)[-1])
    return f'<figure><img alt="{name}" src="data:image/png;base64,{data}"><figcaption>{name}</figcaption></figure>'


def report_html(title: str, intro: str, sections: Sequence[Section]) -> str:
    """The whole page: the title, the protocol paragraph, then every section's text, table and figures."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p>{html.escape(intro)}</p>",
    ]
    for sec in sections:
        parts.append(f"<section><h2>{html.escape(sec.heading)}</h2>")
        if sec.text:
            parts.append(f"<p>{html.escape(sec.text)}</p>")
        if sec.table is not None:
            parts.append(table_html(sec.table))
        parts += [figure_html(p) for p in sec.figures]
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_report_html(path: str, title: str, intro: str, sections: Sequence[Section]) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(report_html(title, intro, sections))
