"""The study builds only the sources it trains and evaluates on, whatever else its catalog declares."""

from __future__ import annotations

import pytest

from lyftprep.torch.study import load_study, run_study

STUDY = """\
version: 1
name: sources
catalog: ../catalog.yaml
models:
  trackfree: {inputs: trackfree}
small:
  catalog:
    version: 1
    cache: cache
    sources:
      tr: {synthetic: {scenes: 1, seed: 0, frames: 30}}
      big: {synthetic: {scenes: 1, seed: 2, frames: 30}}
      va: {synthetic: {scenes: 1, seed: 1, frames: 30}, split: validation}
    default_sources: [tr, big]
    noise: {settings: [none]}
  train: {source: tr}
  evaluate: {source: va, noise: all, workers: 0}
  build: {workers: 0}
  out: run
"""


class _Stop(Exception):
    pass


def test_the_study_builds_only_its_two_sources(tmp_path, monkeypatch):
    import types

    import lyftprep.pipeline.runner as runner

    seen = []

    def fake_build(cfg, **kwargs):  # records each build; stops the study before it trains
        seen.append((list(cfg.sources), kwargs.get("noise")))
        if len(seen) == 2:
            raise _Stop
        return types.SimpleNamespace(failures=[])

    monkeypatch.setattr(runner, "run_build", fake_build)
    path = tmp_path / "study.yaml"
    path.write_text(STUDY)
    with pytest.raises(_Stop):
        run_study(load_study(path, small=True), log=lambda *a: None)
    assert seen == [(["tr"], ["none"]), (["va"], ["none"])]  # the train source, then the scored one; not `big`
