"""The small study's HTML report opens in a headless browser and shows its tables and figures (issue 26).

The page is rendered from the committed ``docs/study_small/results.json`` through ``lyftprep report --html``
(the same sections the study writes), then Chromium takes a screenshot of it. Skipped, with the reason, where no
Chromium is installed (it is not a Python dependency; Debian's ``chromium`` package provides it).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from PIL import Image

from lyftprep.cli import main

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "study_small" / "results.json"
BROWSER = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)
# matplotlib's first colour (tab:blue, #1f77b4): only the embedded figures draw it, the tables do not
FIGURE_BLUE = np.array([0x1F, 0x77, 0xB4])


@pytest.mark.skipif(BROWSER is None, reason="no headless browser (chromium) on this machine")
def test_the_study_report_renders_in_a_headless_browser(tmp_path, capsys):
    rows = json.loads(RESULTS.read_text())["rows"]
    csv = tmp_path / "results.csv"
    pl.DataFrame(rows, infer_schema_length=None).write_csv(csv)
    page = tmp_path / "report.html"
    code = main(["report", str(csv), "--html", str(page), "--out-dir", str(tmp_path / "img")])
    assert code == 0, capsys.readouterr().out
    html = page.read_text()  # every section of the committed run, the perception-noise sweep's figure embedded
    figures = sorted(p.name for p in (tmp_path / "img").glob("*.png"))
    assert "study_perception_noise.png" in figures and "study_train_eval.png" in figures
    assert html.count("data:image/png;base64,") == len(figures)
    assert "Prediction under perception noise" in html and "Training under noise: ADE" in html
    shot = tmp_path / "shot.png"
    argv = [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,2400", f"--screenshot={shot}",
            page.as_uri()]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and shot.exists(), done.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert img.shape == (2400, 1200, 3)
    ink = (img < 200).all(axis=2)  # text, table rules, plot axes
    assert ink.mean() > 0.01, "the page rendered (nearly) blank"
    top = ink[:60].any(axis=1)  # the title is drawn at the top of the page
    assert top.any(), "no title at the top of the page"
    blue = (np.abs(img.astype(int) - FIGURE_BLUE) <= 8).all(axis=2)
    assert blue.sum() > 2000, "no embedded figure drawn (matplotlib's blue bars/lines not on the page)"
