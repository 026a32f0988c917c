"""The whole study as one declared experiment (``pipelines/study.yaml``): build the noise settings of its two
sources, train the three models on the train source's dataset identities (and each track-based model also on
each of ``train.also_noise``, buildable settings: training under noise), evaluate each on the validation source
under every noise setting and subset with the declared protocol (pipelines/PROTOCOL.md), report: ``report.md``
and ``report.html`` (one self-contained page, figures embedded) from the same sections (the paper's tables from
the models trained on ``train.noise``; the train-setting × eval-setting matrix from all of them).

The evaluation source is never the training one unless ``evaluate.allow_train_source: true``; this is checked
before anything is built.

``lyftprep train --study pipelines/study.yaml [--small]``. Every step is resumable: a built shard is not rebuilt,
a finished model is not retrained, an evaluation already written for a finished checkpoint is reused.
``small:`` in the file holds overrides (merged into the rest) for a run that fits a laptop CPU in minutes.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl
import yaml

from lyftprep.errors import BadInputError
from lyftprep.torch.config import TrainConfig, config_from_mapping, read_yaml
from lyftprep.torch.protocol import DEFAULT_PROTOCOL, check_protocol, scoring_source, source_origin

STUDY_VERSION = 1
TOP_KEYS = {"version", "name", "catalog", "train", "evaluate", "models", "training", "build", "out", "report", "small"}


def merge(base: Any, over: Any) -> Any:
    """Deep merge of mappings (``over`` wins; lists and scalars are replaced)."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(base.get(k), v) if k in base else v
        return out
    return over


@dataclass(frozen=True)
class Study:
    path: str
    name: str
    catalog: str | dict
    out: str
    train_source: str | None
    train_noise: str
    also_train_noise: tuple[str, ...]  # track-based models are also trained on each of these (buildable) settings
    eval_source: str | None  # None: the catalog's only validation-split source
    eval_noise: list[str] | str  # a list, or "all"
    protocol: str  # paper | available (lyftprep.torch.protocol)
    allow_train_source: bool  # score on the training source all the same
    subsets: dict[str, str | None]
    models: dict[str, dict]
    training: dict
    build_workers: int | None
    report_dir: str
    report_prefix: str
    modes_p: float
    tracking_scores: bool
    perception_noise: tuple[str, ...]  # detection-noise compositions scored as tracking on the eval source
    eval_batch_size: int
    eval_workers: int
    # ``evaluate.lyft_source``: a chopped validation set (a source with ``ground_truth:``) the report also scores
    # with l5kit's metrics, in a table of its own (PROTOCOL.md, "Lyft evaluation"); None: no such table
    lyft_source: str | None = None


def _where(path: str, key: str) -> str:
    return f"study '{path}', key '{key}'"


def _map(path: str, key: str, obj: Any) -> dict:
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise BadInputError(_where(path, key), f"expected a mapping, got {type(obj).__name__}")
    return obj


def _names(path: str, key: str, obj: Any) -> list[str]:
    if not (isinstance(obj, list) and all(isinstance(n, str) for n in obj)):
        raise BadInputError(_where(path, key), "expected a list of noise setting names")
    return obj


def load_study(path: str | os.PathLike[str], small: bool = False) -> Study:
    """Read and validate a study file; ``small`` merges its ``small:`` overrides. Relative paths are relative to
    the file."""
    path = str(path)
    doc = _map(path, "(top level)", read_yaml(path))
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        raise BadInputError(_where(path, unknown[0]), f"unknown key; allowed: {', '.join(sorted(TOP_KEYS))}")
    if doc.get("version", STUDY_VERSION) != STUDY_VERSION:
        raise BadInputError(_where(path, "version"), f"this lyftprep reads study version {STUDY_VERSION}")
    if small:
        if "small" not in doc:
            raise BadInputError(_where(path, "small"), "--small given but the study declares no 'small:' overrides")
        doc = merge(doc, _map(path, "small", doc["small"]))
    base = Path(path).resolve().parent

    def rel(value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise BadInputError(_where(path, key), f"expected a path, got {value!r}")
        p = Path(os.path.expanduser(value))
        return str(p if p.is_absolute() else (base / p).resolve())

    catalog = doc.get("catalog")
    if isinstance(catalog, str):
        catalog = rel(catalog, "catalog")
    elif not isinstance(catalog, dict):
        raise BadInputError(_where(path, "catalog"), "expected a catalog file or an inline catalog mapping")
    train = _map(path, "train", doc.get("train"))
    ev = _map(path, "evaluate", doc.get("evaluate"))
    models = _map(path, "models", doc.get("models"))
    if not models:
        raise BadInputError(_where(path, "models"), "declare at least one model")
    for name, m in models.items():
        m = _map(path, f"models.{name}", m)
        config_from_mapping(m, _where(path, f"models.{name}"))  # validates the keys now
    training = _map(path, "training", doc.get("training"))
    config_from_mapping(training, _where(path, "training"))
    also = _names(path, "train.also_noise", train.get("also_noise", []))
    noise = ev.get("noise", "all")
    if noise != "all" and not (isinstance(noise, list) and all(isinstance(n, str) for n in noise)):
        raise BadInputError(_where(path, "evaluate.noise"), "expected 'all' or a list of noise setting names")
    subsets = _map(path, "evaluate.subsets", ev.get("subsets")) or None
    if subsets is None:
        from lyftprep.torch.evaluate import STUDY_SUBSETS

        subsets = dict(STUDY_SUBSETS)
    protocol = check_protocol(str(ev.get("protocol", DEFAULT_PROTOCOL)), _where(path, "evaluate.protocol"))
    allow = ev.get("allow_train_source", False)
    if not isinstance(allow, bool):
        raise BadInputError(_where(path, "evaluate.allow_train_source"), f"expected true or false, got {allow!r}")
    report = _map(path, "report", doc.get("report"))
    build = _map(path, "build", doc.get("build"))
    return Study(
        path=str(Path(path).resolve()),
        name=str(doc.get("name", Path(path).stem)),
        catalog=catalog,
        out=rel(doc.get("out", "runs/study"), "out"),
        train_source=train.get("source"),
        train_noise=str(train.get("noise", "none")),
        also_train_noise=tuple(dict.fromkeys(n for n in also if n != str(train.get("noise", "none")))),
        eval_source=ev.get("source"),
        eval_noise=noise,
        protocol=protocol,
        allow_train_source=allow,
        subsets=dict(subsets),
        models={k: dict(v or {}) for k, v in models.items()},
        training=training,
        build_workers=build.get("workers"),
        report_dir=rel(report.get("dir", "docs/img"), "report.dir"),
        report_prefix=str(report.get("prefix", "study_")),
        modes_p=float(report.get("modes_p", 0.01)),
        tracking_scores=bool(report.get("tracking_scores", True)),
        perception_noise=tuple(_names(path, "report.perception_noise", report.get("perception_noise", []))),
        eval_batch_size=int(ev.get("batch_size", 8)),
        eval_workers=int(ev.get("workers", 0)),
        lyft_source=None if ev.get("lyft_source") is None else str(ev["lyft_source"]),
    )


def catalog_path(study: Study) -> str:
    """The study's catalog file (an inline catalog is written into the run folder)."""
    if isinstance(study.catalog, str):
        return study.catalog
    os.makedirs(study.out, exist_ok=True)
    path = os.path.join(study.out, "catalog.yaml")
    text = "# written by lyftprep from the study's inline catalog (" + study.path + ")\n"
    text += yaml.safe_dump(study.catalog, sort_keys=False)
    if not os.path.exists(path) or Path(path).read_text() != text:
        Path(path).write_text(text)
    return path


TRACK_BASED = ("trackbased", "hybrid")  # the inputs that carry identities (the track-free model has none)


def model_config(study: Study, name: str, catalog: str, source: str, noise: str | None = None) -> TrainConfig:
    """Model ``name``'s training run: the study's training settings, the model's own, trained on ``source`` (the
    study's train source as resolved against its catalog, :func:`study_sources`) with the identities of
    ``noise`` (default: ``train.noise``; another one gets its own run folder, ``<name>.train-<noise>``)."""
    where = _where(study.path, f"models.{name}")
    cfg = config_from_mapping(study.training, _where(study.path, "training"))
    cfg = config_from_mapping(study.models[name], where, base=cfg)
    noise = study.train_noise if noise is None else noise
    folder = name if noise == study.train_noise else f"{name}.train-{noise}"
    return cfg.replace(catalog=catalog, out=os.path.join(study.out, folder), source=source, noise=noise)


def training_runs(study: Study) -> list[tuple[str, str]]:
    """(model, train setting) of every run: each model on ``train.noise``, then each track-based model on each
    of ``train.also_noise``."""
    runs = [(name, study.train_noise) for name in study.models]
    for noise in study.also_train_noise:
        for name, m in study.models.items():
            if config_from_mapping(m, _where(study.path, f"models.{name}")).inputs in TRACK_BASED:
                runs.append((name, noise))
    return runs


def study_sources(study: Study, cfg) -> tuple[str, str]:
    """(train, eval) source names of the study's catalog ``cfg``; the eval source is never the training one
    unless ``evaluate.allow_train_source`` (checked before anything is built or trained)."""
    train = study.train_source
    if train is None:
        if len(cfg.sources) != 1:
            raise BadInputError(_where(study.path, "train.source"), f"name one of {', '.join(cfg.sources)}")
        train = next(iter(cfg.sources))
    trained = (cfg.path, train, source_origin(cfg.source(train)))
    return train, scoring_source(cfg, trained, study.eval_source, study.allow_train_source)


def _evaluate_model(study: Study, name: str, out: str, noise: list[str], cat_path: str, source: str, log):
    """The model's evaluation table, reused when its checkpoint, source and protocol are those of the last run."""
    from lyftprep.torch.evaluate import evaluate
    from lyftprep.torch.train import CHECKPOINT, load_checkpoint

    ckpt = os.path.join(out, CHECKPOINT)
    eval_csv, stamp_path = os.path.join(out, "eval.csv"), os.path.join(out, "eval.stamp")
    stamp = f"step {load_checkpoint(ckpt)['step']}, source {source}, protocol {study.protocol}"
    if os.path.exists(eval_csv) and os.path.exists(stamp_path) and Path(stamp_path).read_text() == stamp:
        cached = pl.read_csv(eval_csv)
        if set(cached["noise"].unique().to_list()) >= set(noise):
            log(f"[study {study.name}] 3/4 evaluate {name}: reusing {eval_csv}")
            return cached
    log(f"[study {study.name}] 3/4 evaluate {name} on {source}: {len(noise)} noise setting(s), {study.protocol}")
    df = evaluate(
        ckpt,
        noise,
        study.subsets,
        catalog=cat_path,
        source=source,
        batch_size=study.eval_batch_size,
        workers=study.eval_workers,
        protocol=study.protocol,
        allow_train_source=study.allow_train_source,
        log=log,
    )
    df.write_csv(eval_csv)
    Path(stamp_path).write_text(stamp)
    return df


def _lyft_source(study: Study, cfg) -> str | None:
    """The declared ``evaluate.lyft_source``, checked: a source of the catalog with a ``ground_truth:``."""
    name = study.lyft_source
    if name is None:
        return None
    if name not in cfg.sources:
        raise BadInputError(_where(study.path, "evaluate.lyft_source"), f"no source '{name}' in '{cfg.path}'")
    if cfg.source(name).ground_truth is None:
        raise BadInputError(
            _where(study.path, "evaluate.lyft_source"), f"source '{name}' has no ground_truth (a chopped set's gt.csv)"
        )
    return name


def _lyft_model(study: Study, out: str, noise: list[str], cat_path: str, source: str, log) -> pl.DataFrame:
    """l5kit's metrics of one trained model on the chopped validation set, per noise setting."""
    from lyftprep.torch.evaluate import MODEL_NAMES, open_for_scoring
    from lyftprep.torch.predict import lyft_table
    from lyftprep.torch.train import CHECKPOINT

    ckpt = os.path.join(out, CHECKPOINT)
    model, cat, source, dev = open_for_scoring(ckpt, cat_path, None, source, study.allow_train_source, "auto")
    log(f"[study {study.name}] 3/4 Lyft metrics of {MODEL_NAMES[model.spec.inputs]} on {source}")
    table = lyft_table(model, cat, source, noise, study.eval_batch_size, dev, log=log)
    return table.with_columns(pl.lit(MODEL_NAMES[model.spec.inputs]).alias("model")).select(
        "model", pl.all().exclude("model")
    )


def _lyft_section(table: pl.DataFrame, out: str, source: str):
    """l5kit's metrics of the models trained on ``train.noise`` (all columns also in ``lyft_metrics.csv``)."""
    from lyftprep.torch.report import Section

    table.write_csv(os.path.join(out, "lyft_metrics.csv"))
    keep = ["model", "noise", "agents", "neg_multi_log_likelihood", "rmse", "average_displacement_error_oracle",
            "final_displacement_error_oracle", "predicted_shared_cell", "predicted_not_in_sample"]  # fmt: skip
    text = (
        "l5kit's metrics on the chopped validation set (every masked agent, ADE over all 50 steps whatever is "
        'available, FDE at step 50): not comparable with the tables above (pipelines/PROTOCOL.md, "Lyft '
        'evaluation"). All columns in `lyft_metrics.csv`.'
    )
    return Section(
        f"Lyft metrics ({source}, l5kit's protocol)", table.select([c for c in keep if c in table.columns]), text
    )


def _tracking_section(cat_path: str, source: str, noise: list[str]):
    """The tracking scores of the evaluated noise settings (or, as its text, why they are missing)."""
    from lyftprep.catalog import Catalog
    from lyftprep.torch.report import TRACKING_COLUMNS, Section, tracking_scores

    heading = "Tracking scores of the noise settings (eval source)"
    try:
        cat = Catalog.open(cat_path)
        # the detection-noise settings have their own table (the perception section's): not twice
        names = [n for n in noise if n != "none" and cat.config.setting(n).kind != "detection"]
        scores = tracking_scores(cat, source, names)
    except Exception as exc:  # the tables above stand on their own; say why this one is missing
        return Section(heading, text=f"tracking scores not computed: {exc}")
    keep = [c for c in TRACKING_COLUMNS if c in scores.columns]
    return Section(heading, scores.select(keep or scores.columns[:8]))


def _perception_section(cat_path: str, source: str, names: Sequence[str]):
    """Tracking under detection noise on the eval source (the compositions run directly on the scenes; the
    prediction models' scores under them are the report's perception-noise section)."""
    from lyftprep.catalog import Catalog
    from lyftprep.torch.report import Section, perception_scores

    heading = "Tracking under perception noise (eval source; scored as tracking)"
    try:
        table = perception_scores(Catalog.open(cat_path), source, list(names))
    except Exception as exc:  # the tables above stand on their own; say why this one is missing
        return Section(heading, text=f"not computed: {exc}")
    text = (
        "Each composition runs directly on the scenes (lyftprep.tracking.composition), the same noise as the "
        "built setting the models are evaluated on. gt_detection_missing / _duplicated: ground-truth agent rows "
        "(of gt_agent_rows, every frame of every agent) whose own present detection is missing or doubled; such "
        "agents stay scored (pipelines/PROTOCOL.md)."
    )
    return Section(heading, table, text=text)


def _check_noise_names(study: Study, cfg) -> None:
    """Before anything is built: ``report.perception_noise`` must be detection-noise compositions that parse
    (with the catalog's ``noise_hooks``). Training settings (detection-noise ones included) must be declared in
    the catalog (checked by the caller)."""
    from lyftprep.tracking.composition import Composition
    from lyftprep.tracking.perception import is_detection_noise

    for n in study.perception_noise:
        if not is_detection_noise(n):
            raise BadInputError(
                _where(study.path, "report.perception_noise"), f"{n!r} is not a detection-noise composition"
            )
        try:
            Composition.parse(n, cfg.noise_seed, cfg.noise_hooks)
        except BadInputError as exc:
            raise BadInputError(_where(study.path, "report.perception_noise"), str(exc)) from exc


def build_plan(
    study: Study, train_source: str, eval_source: str, lyft_source: str | None, noise: Sequence[str]
) -> list[tuple[list[str], list[str]]]:
    """(sources, settings) of each build: the train source gets the settings models are trained on, the scored
    sources every evaluated one (a detection setting builds new samples: the train source needs only its own)."""
    trained = list(dict.fromkeys([study.train_noise, *study.also_train_noise]))
    scored = list(dict.fromkeys([eval_source] + ([lyft_source] if lyft_source else [])))
    if train_source in scored:  # scoring the training source (allow_train_source): one build of everything
        return [(scored, list(dict.fromkeys([*trained, *noise])))]
    return [([train_source], trained), (scored, list(dict.fromkeys(noise)))]


def run_study(study: Study, log=print) -> str:
    """Run every step; returns the report's Markdown."""
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build
    from lyftprep.torch.report import (
        TRAIN_NOISE,
        protocol_text,
        report_markdown,
        report_sections,
        sections_markdown,
        train_eval_sections,
        write_json,
    )
    from lyftprep.torch.report_html import write_report_html
    from lyftprep.torch.train import train

    t_start = time.perf_counter()
    os.makedirs(study.out, exist_ok=True)
    cat_path = catalog_path(study)
    cfg = load_catalog(cat_path)
    train_source, eval_source = study_sources(study, cfg)
    noise = cfg.noise_names if study.eval_noise == "all" else list(study.eval_noise)
    _check_noise_names(study, cfg)
    for n in [*noise, study.train_noise, *study.also_train_noise]:
        cfg.setting(n)  # unknown names fail here, naming the catalog
    log(
        f"[study {study.name}] train on '{train_source}' ({cfg.source(train_source).split} split), evaluate on "
        f"'{eval_source}' ({cfg.source(eval_source).split} split), {study.protocol} protocol"
    )
    t = time.perf_counter()
    lyft_source = _lyft_source(study, cfg)
    for sources, settings in build_plan(study, train_source, eval_source, lyft_source, noise):
        log(f"[study {study.name}] 1/4 build: {len(settings)} noise setting(s) of {', '.join(sources)}")
        used = cfg.selected(sources)  # what `lyftprep build --source A --source B` builds, not the others
        report = run_build(used, noise=settings, workers=study.build_workers, progress=False, log=log)
        if report.failures:
            raise BadInputError(
                f"catalog '{cat_path}'", f"{len(report.failures)} shard(s) failed to build (see the ledger)"
            )
    log(f"[study {study.name}] build done in {time.perf_counter() - t:.1f} s")

    results, lyft = [], []
    runs = training_runs(study)
    for i, (name, train_noise) in enumerate(runs, 1):
        mcfg = model_config(study, name, cat_path, train_source, train_noise)
        log(
            f"[study {study.name}] 2/4 train {name} ({i}/{len(runs)}) on '{train_noise}': {mcfg.inputs}, "
            f"{mcfg.backbone}"
        )
        t = time.perf_counter()
        summary = train(mcfg, log=log)
        log(
            f"[study {study.name}] {name}: {summary.steps} iterations, loss {summary.first_loss:.3f} → "
            f"{summary.last_loss:.3f} ({time.perf_counter() - t:.1f} s)"
        )
        scores = _evaluate_model(study, name, mcfg.out, noise, cat_path, eval_source, log)
        results.append(scores.with_columns(pl.lit(train_noise).alias(TRAIN_NOISE)))
        if lyft_source and train_noise == study.train_noise:
            lyft.append(_lyft_model(study, mcfg.out, noise, cat_path, lyft_source, log))
    df = pl.concat(results, how="diagonal_relaxed")
    results_csv = os.path.join(study.out, "results.csv")
    df.write_csv(results_csv)
    write_json(df, os.path.join(study.out, "results.json"))
    log(f"[study {study.name}] 4/4 report")
    base = df.filter(pl.col(TRAIN_NOISE) == study.train_noise)  # the paper's tables: models on train.noise
    sections = report_sections(base, study.report_dir, study.report_prefix, study.modes_p)
    sections += train_eval_sections(df, study.report_dir, study.report_prefix)
    title = f"Study: {study.name}"
    text = report_markdown(title, df, sections)
    if lyft:
        lyft_sec = _lyft_section(pl.concat(lyft, how="diagonal_relaxed"), study.out, lyft_source)
        sections.append(lyft_sec)
        text += "\n" + "\n".join(sections_markdown([lyft_sec]))
    if study.tracking_scores:
        track = _tracking_section(cat_path, eval_source, noise)
        sections.append(track)
        text += "\n" + "\n".join(sections_markdown([track])) if track.table is not None else f"\n\n({track.text})\n"
    if study.perception_noise:
        log(f"[study {study.name}] 4/4 tracking under {len(study.perception_noise)} detection-noise composition(s)")
        perc = _perception_section(cat_path, eval_source, study.perception_noise)
        sections.append(perc)
        text += "\n" + "\n".join(sections_markdown([perc]))
    pngs = [p for sec in sections for p in sec.figures]
    md, page = os.path.join(study.out, "report.md"), os.path.join(study.out, "report.html")
    Path(md).write_text(text + "\n")
    write_report_html(page, title, protocol_text(df), sections)  # the same sections, figures embedded
    log(text)
    wrote = f"{results_csv}, results.json, {md}, {page} and {len(pngs)} figure(s): {', '.join(pngs)}"
    log(f"[study {study.name}] wrote {wrote}")
    log(f"[study {study.name}] total {time.perf_counter() - t_start:.1f} s")
    return text
