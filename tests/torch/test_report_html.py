"""The HTML report is one self-contained page: every section's table and figure is in it, the figures decode."""

from __future__ import annotations

import base64
import binascii
import io
from html.parser import HTMLParser

import pytest
from PIL import Image

from lyftprep.torch.report import report_sections, train_eval_sections
from lyftprep.torch.report_html import report_html
from tests.torch.test_report import _matrix_results, _results


class _Page(HTMLParser):
    """The page's tables (rows of cell texts), images (src) and every other URL it refers to."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.links, self.headings = [], [], [], []
        self._cell, self._in_h2 = None, False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""
        elif tag == "h2":
            self._in_h2 = True
            self.headings.append("")
        if tag == "img":
            self.images.append(attrs["src"])
        elif "src" in attrs or "href" in attrs:
            self.links.append(attrs.get("src") or attrs.get("href"))

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell)
            self._cell = None
        elif tag == "h2":
            self._in_h2 = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
        if self._in_h2:
            self.headings[-1] += data


def check_page(text: str, sections) -> _Page:
    """Every section of ``sections`` is in the page with its table (same shape, same header) and its figures
    (embedded PNGs that decode to the written files); nothing outside the page is referred to."""
    page = _Page()
    page.feed(text)
    assert text.startswith("<!DOCTYPE html>") and page.links == []
    assert page.headings == [s.heading for s in sections]
    tables = [s.table for s in sections if s.table is not None]
    assert len(page.tables) == len(tables)
    for got, want in zip(page.tables, tables, strict=True):
        assert got[0] == want.columns and len(got) == want.height + 1
    figures = [p for s in sections for p in s.figures]
    assert len(page.images) == len(figures) and figures
    for src, path in zip(page.images, figures, strict=True):
        head, _, data = src.partition(",")
        assert head == "data:image/png;base64"
        raw = base64.b64decode(data, validate=True)
        assert raw == open(path, "rb").read()
        Image.open(io.BytesIO(raw)).verify()
    return page


def test_html_report_holds_every_table_and_figure(tmp_path):
    df = _matrix_results()
    sections = report_sections(df.filter(df["train_noise"] == "none"), str(tmp_path), "h_") + train_eval_sections(
        df, str(tmp_path), "h_"
    )
    page = check_page(report_html("Study: <tiny>", "Protocol `paper`.", sections), sections)
    assert page.tables[0][1][0] == "track-free CNN"
    matrix = page.tables[len(page.tables) - 4]  # the ADE matrix: the first of the last four
    assert matrix[1][:3] == ["track-based CNN", "none", "100.000"]


def test_html_report_escapes_text(tmp_path):
    sections = report_sections(_results(), str(tmp_path), "e_")
    text = report_html("a <b> & c", "x < y", sections)
    assert "<title>a &lt;b&gt; &amp; c</title>" in text and "<p>x &lt; y</p>" in text
    with pytest.raises((AssertionError, binascii.Error)):  # a figure that does not decode is found
        check_page(text.replace("data:image/png;base64,", "data:image/png;base64,!"), sections)
