"""The whole study as one declared experiment (``pipelines/study.yaml``): build the noise settings of its two
sources, train the three models on the train source's dataset identities, evaluate each on the validation source
under every noise setting and subset with the declared protocol (pipelines/PROTOCOL.md), report.

The evaluation source is never the training one unless ``evaluate.allow_train_source: true``; this is checked
before anything is built.

``lyftprep train --study pipelines/study.yaml [--small]``. Every step is resumable: a built shard is not rebuilt,
a finished model is not retrained, an evaluation already written for a finished checkpoint is reused.
``small:`` in the file holds overrides (merged into the rest) for a run that fits a laptop CPU in minutes.
"""

from __future__ import annotations

import os
import time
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


def model_config(study: Study, name: str, catalog: str, source: str) -> TrainConfig:
    """Model ``name``'s training run: the study's training settings, the model's own, trained on ``source`` (the
    study's train source as resolved against its catalog, :func:`study_sources`)."""
    where = _where(study.path, f"models.{name}")
    cfg = config_from_mapping(study.training, _where(study.path, "training"))
    cfg = config_from_mapping(study.models[name], where, base=cfg)
    return cfg.replace(
        catalog=catalog,
        out=os.path.join(study.out, name),
        source=source,
        noise=study.train_noise,
    )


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


def _lyft_section(table: pl.DataFrame, out: str, source: str) -> str:
    from lyftprep.torch.evaluate import markdown_table

    table.write_csv(os.path.join(out, "lyft_metrics.csv"))
    keep = ["model", "noise", "agents", "neg_multi_log_likelihood", "rmse", "average_displacement_error_oracle",
            "final_displacement_error_oracle", "predicted_shared_cell", "predicted_not_in_sample"]  # fmt: skip
    return (
        f"\n## Lyft metrics ({source}, l5kit's protocol)\n\nl5kit's metrics on the chopped validation set (every "
        "masked agent, ADE over all 50 steps whatever is available, FDE at step 50): not comparable with the tables "
        'above (pipelines/PROTOCOL.md, "Lyft evaluation"). All columns in `lyft_metrics.csv`.\n\n'
        + markdown_table(table.select([c for c in keep if c in table.columns]))
        + "\n"
    )


def _tracking_section(cat_path: str, source: str, noise: list[str]) -> str:
    """The tracking scores of the evaluated noise settings (or why they are missing)."""
    from lyftprep.catalog import Catalog
    from lyftprep.torch.evaluate import markdown_table
    from lyftprep.torch.report import TRACKING_COLUMNS, tracking_scores

    try:
        scores = tracking_scores(Catalog.open(cat_path), source, [n for n in noise if n != "none"])
    except Exception as exc:  # the tables above stand on their own; say why this one is missing
        return f"\n(tracking scores not computed: {exc})\n"
    keep = [c for c in TRACKING_COLUMNS if c in scores.columns]
    table = scores.select(keep or scores.columns[:8])
    return "\n## Tracking scores of the noise settings (eval source)\n\n" + markdown_table(table) + "\n"


def run_study(study: Study, log=print) -> str:
    """Run every step; returns the report's Markdown."""
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build
    from lyftprep.torch.report import write_json, write_report
    from lyftprep.torch.train import train

    t_start = time.perf_counter()
    os.makedirs(study.out, exist_ok=True)
    cat_path = catalog_path(study)
    cfg = load_catalog(cat_path)
    train_source, eval_source = study_sources(study, cfg)
    noise = cfg.noise_names if study.eval_noise == "all" else list(study.eval_noise)
    for n in [*noise, study.train_noise]:
        cfg.setting(n)  # unknown names fail here, naming the catalog
    needed = list(dict.fromkeys([study.train_noise, *noise]))
    log(
        f"[study {study.name}] train on '{train_source}' ({cfg.source(train_source).split} split), evaluate on "
        f"'{eval_source}' ({cfg.source(eval_source).split} split), {study.protocol} protocol"
    )
    log(f"[study {study.name}] 1/4 build: {len(needed)} noise setting(s) of '{train_source}', '{eval_source}'")
    t = time.perf_counter()
    lyft_source = _lyft_source(study, cfg)
    built = [train_source, eval_source] + ([lyft_source] if lyft_source else [])
    used = cfg.selected(list(dict.fromkeys(built)))  # what `lyftprep build --source A --source B` builds
    report = run_build(used, noise=needed, workers=study.build_workers, progress=False, log=log)  # not the others
    if report.failures:
        raise BadInputError(
            f"catalog '{cat_path}'", f"{len(report.failures)} shard(s) failed to build (see the ledger)"
        )
    log(f"[study {study.name}] build done in {time.perf_counter() - t:.1f} s")

    results, lyft = [], []
    for i, name in enumerate(study.models, 1):
        mcfg = model_config(study, name, cat_path, train_source)
        log(f"[study {study.name}] 2/4 train {name} ({i}/{len(study.models)}): {mcfg.inputs}, {mcfg.backbone}")
        t = time.perf_counter()
        summary = train(mcfg, log=log)
        log(
            f"[study {study.name}] {name}: {summary.steps} iterations, loss {summary.first_loss:.3f} → "
            f"{summary.last_loss:.3f} ({time.perf_counter() - t:.1f} s)"
        )
        results.append(_evaluate_model(study, name, mcfg.out, noise, cat_path, eval_source, log))
        if lyft_source:
            lyft.append(_lyft_model(study, mcfg.out, noise, cat_path, lyft_source, log))
    df = pl.concat(results, how="diagonal_relaxed")
    results_csv = os.path.join(study.out, "results.csv")
    df.write_csv(results_csv)
    write_json(df, os.path.join(study.out, "results.json"))
    log(f"[study {study.name}] 4/4 report")
    text, pngs = write_report(
        df, study.report_dir, prefix=study.report_prefix, title=f"Study: {study.name}", modes_p=study.modes_p
    )
    if lyft:
        text += _lyft_section(pl.concat(lyft, how="diagonal_relaxed"), study.out, lyft_source)
    if study.tracking_scores:
        text += _tracking_section(cat_path, eval_source, noise)
    md = os.path.join(study.out, "report.md")
    Path(md).write_text(text + "\n")
    log(text)
    log(f"[study {study.name}] wrote {results_csv}, results.json, {md} and {len(pngs)} figure(s): {', '.join(pngs)}")
    log(f"[study {study.name}] total {time.perf_counter() - t_start:.1f} s")
    return text
