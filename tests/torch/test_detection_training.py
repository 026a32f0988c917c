"""Training and evaluation on a detection-noise setting (issue 26): a model trains on the noisy inputs, and every
evaluation row counts the scored agents whose own present detection is missing or duplicated
(pipelines/PROTOCOL.md), over the same agents as under ``none``."""

from __future__ import annotations

import os

import pytest

from lyftprep.pipeline.config import load_catalog
from lyftprep.pipeline.runner import run_build
from lyftprep.torch.evaluate import evaluate
from lyftprep.torch.train import train
from tests.torch.test_train import _cfg, _quiet

COMPOSITION = "drop-p0.2+jitter-0.3m+tracker-lyft-10hz"
CATALOG = f"""\
version: 1
cache: cache
sources:
  syn: {{synthetic: {{scenes: 1, seed: 0, frames: 30}}, split: train}}
  val: {{synthetic: {{scenes: 1, seed: 3, frames: 30}}, split: validation}}
features: {{raster_size_px: [128, 128], pixel_size_m: 0.5, output_grid: 32, future_steps: 10}}
noise:
  settings: [none, {COMPOSITION}]
"""


@pytest.fixture(scope="module")
def catalog_path(tmp_path_factory) -> str:
    path = os.path.join(tmp_path_factory.mktemp("detnoise-train"), "catalog.yaml")
    with open(path, "w") as fh:
        fh.write(CATALOG)
    report = run_build(load_catalog(path), workers=0, progress=False, log=_quiet)
    assert not report.failures, report.failures
    return path


@pytest.mark.parametrize("inputs", ["trackbased", "hybrid"])
def test_train_and_evaluate_on_a_composition_with_the_tracker(catalog_path, tmp_path, inputs):
    cfg = _cfg(catalog_path, str(tmp_path / "run"), inputs=inputs, noise=COMPOSITION, epochs=1, max_steps=2)
    result = train(cfg, log=_quiet)
    assert result.steps == 2 and result.last_loss is not None
    rows = evaluate(
        str(tmp_path / "run" / "last.pt"), ["none", COMPOSITION], source="val", subsets={"all": None}, log=_quiet
    )
    by_noise = {r["noise"]: r for r in rows.iter_rows(named=True)}
    assert by_noise["none"]["agents"] == by_noise[COMPOSITION]["agents"] > 0  # the same agents are scored
    assert by_noise["none"]["gt_detection_missing"] == 0 == by_noise["none"]["gt_detection_duplicated"]
    assert 0 < by_noise[COMPOSITION]["gt_detection_missing"] < by_noise[COMPOSITION]["agents"]
    assert by_noise[COMPOSITION]["gt_detection_duplicated"] == 0  # no built-in family reports a box twice
