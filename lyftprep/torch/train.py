"""Training: Adam with the study's step decay, atomic checkpoints, exact resume (weights, optimizer, schedule and
the sampler's position in the epoch).

A run folder holds ``last.pt`` (rewritten every ``checkpoint_every`` iterations, at each epoch's end and at the
end) and ``train_log.csv``. Rerunning the same command resumes from ``last.pt``; a finished run is left as is.
"""

from __future__ import annotations

import csv
import math
import os
import pickle
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from lyftprep.errors import BadInputError
from lyftprep.torch.config import TrainConfig
from lyftprep.torch.dataset import ShardDataset, collate
from lyftprep.torch.loss import LaplaceTargets, eval_agents, prediction_loss
from lyftprep.torch.models import ModelSpec, MotionModel, build_model, gather_agents, to_device
from lyftprep.torch.protocol import source_origin
from lyftprep.torch.workers import set_threads, worker_context, worker_init

CHECKPOINT_VERSION = 1
CHECKPOINT = "last.pt"
# Options that may change between a run and its resumption (they do not change what is learned).
RESUMABLE_CHANGES = {
    "epochs",
    "max_steps",
    "workers",
    "loader",
    "compact",  # the compact and dense forms give the model the same image, bit for bit
    "threads",
    "device",
    "checkpoint_every",
    "log_every",
    "resume",
}


@dataclass
class TrainSummary:
    out: str
    steps: int
    epochs_done: int
    first_loss: float | None
    last_loss: float | None
    seconds: float
    samples_per_s: float
    resumed_from: int | None
    done: bool


def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise BadInputError("option 'device'", f"not a torch device: {name!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BadInputError("option 'device'", f"{name!r} requested but no CUDA device is available")
    return dev


def open_catalog(catalog: str, cache: str | None):
    from lyftprep.catalog import Catalog

    return Catalog.open(catalog, cache=cache)


def model_spec(cfg: TrainConfig, params) -> ModelSpec:
    try:
        return ModelSpec(
            inputs=cfg.inputs,
            backbone=cfg.backbone,
            history_steps=params.history_steps,
            future_steps=params.future_steps,
            output_grid=params.output_grid,
            width=cfg.width,
            blocks=cfg.blocks,
            head_channels=cfg.head_channels,
            lstm_hidden=cfg.lstm_hidden,
        )
    except ValueError as exc:
        raise BadInputError("training options", str(exc)) from None


def loss_targets(cfg: TrainConfig, params) -> LaplaceTargets:
    return LaplaceTargets(cfg.alpha_at, cfg.beta_at, cfg.alpha_ct, cfg.beta_ct, params.step_time_s)


# What a checkpoint may hold: state dicts and plain metadata, i.e. what ``torch.load(weights_only=True)`` reads back
# without running any code from the file.
_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


def check_plain(value: object, key: str = "checkpoint") -> None:
    """Refuse anything but dicts, lists, tuples, str, int, float, bool, None and tensors (``key`` names where)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{key}: key {k!r} is a {type(k).__name__}, not str or int")
            check_plain(v, f"{key}[{k!r}]")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_plain(v, f"{key}[{i}]")
    elif not isinstance(value, _PLAIN):
        raise TypeError(f"{key} is a {type(value).__name__}: a checkpoint holds only state dicts and plain data")


def save_checkpoint(path: str | Path, state: dict) -> None:
    """Write atomically (temp file + rename): an interrupted save never leaves a broken ``last.pt``.

    Only plain data is saved, so that :func:`load_checkpoint` can read it with ``weights_only=True``.
    """
    check_plain(state)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """A checkpoint's state, read with ``weights_only=True``: a file from elsewhere cannot run code on load."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise BadInputError(f"checkpoint '{path}'", "no such file") from None
    except pickle.UnpicklingError as exc:
        found = next((line for line in str(exc).splitlines() if "GLOBAL" in line), "").strip()
        raise BadInputError(
            f"checkpoint '{path}'",
            "refused: it holds pickled objects, not only tensors and plain data, and loading it could run code"
            + (f" ({found})" if found else "")
            + "; lyftprep writes no such checkpoints: train again with `lyftprep train`",
        ) from None
    except Exception as exc:
        raise BadInputError(f"checkpoint '{path}'", f"unreadable: {str(exc).splitlines()[0]}") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION or "model" not in state:
        raise BadInputError(f"checkpoint '{path}'", f"not a lyftprep checkpoint (version {CHECKPOINT_VERSION})")
    return state


def model_from_checkpoint(state: dict, device: torch.device | str = "cpu") -> MotionModel:
    model = build_model(state["model_spec"])
    model.load_state_dict(state["model"])
    return model.to(device).eval()


def _check_resumable(path: Path, saved: dict, cfg: TrainConfig) -> None:
    now = cfg.to_dict()
    for key, value in saved.items():
        if key in RESUMABLE_CHANGES or key in ("out", "catalog", "cache"):
            continue
        if now.get(key) != value:
            raise BadInputError(
                f"checkpoint '{path}', key '{key}'",
                f"the run was started with {value!r}, now {now.get(key)!r}: use another --out or --no-resume",
            )


def make_loader(
    ds,
    batch_size: int,
    sampler=None,
    workers: int = 0,
    pin: bool = False,
    persistent: bool = False,
    kind: str = "shard",
):
    """A collating loader. ``workers`` = 0: in this process (a DataLoader; its thread pools are the caller's).
    Otherwise ``kind`` ``shard``: a :class:`~lyftprep.torch.loader.ShardLoader` (shared-memory slots; ~2-4× the
    DataLoader's rate on big samples), or ``torch``: a DataLoader whose workers start from a forkserver (see
    :func:`worker_context`). Workers of both run every thread pool at one thread (:func:`worker_init`)."""
    if workers and kind == "shard":
        from lyftprep.torch.loader import ShardLoader

        return ShardLoader(ds, batch_size, sampler, workers=workers, pin_memory=pin)
    if kind not in ("shard", "torch"):
        raise BadInputError("option 'loader'", f"expected 'shard' or 'torch', got {kind!r}")
    return DataLoader(
        ds,
        batch_size=batch_size,
        sampler=sampler,
        shuffle=False,
        collate_fn=collate,
        num_workers=workers,
        pin_memory=pin,
        worker_init_fn=worker_init if workers else None,
        multiprocessing_context=worker_context() if workers else None,
        persistent_workers=persistent and workers > 0,
    )


def train(cfg: TrainConfig, log=print) -> TrainSummary:
    """Train one model as ``cfg`` says (resuming from ``cfg.out/last.pt`` when it exists and ``cfg.resume``)."""
    if cfg.threads:
        set_threads(cfg.threads)  # this process's pools (torch, OpenCV, BLAS); loader workers use one thread each
    device = select_device(cfg.device)
    cat = open_catalog(cfg.catalog, cfg.cache)
    params = cat.config.features
    spec = model_spec(cfg, params)
    ds = ShardDataset(cat, cfg.source, cfg.noise, inputs=cfg.inputs, compact=cfg.compact, query=cfg.query)
    if len(ds) < cfg.batch_size:
        raise BadInputError(
            f"source '{ds.source}', noise '{cfg.noise}'", f"{len(ds)} samples: fewer than one batch of {cfg.batch_size}"
        )
    # shard-aware and prefetching from a bucket bigger than the local cache (ShardDataset.epoch_sampler)
    sampler = ds.epoch_sampler(cfg.batch_size, seed=cfg.seed)
    torch.manual_seed(cfg.seed)
    model = build_model(spec).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.lr_decay_every), gamma=cfg.lr_decay)
    targets = loss_targets(cfg, params)
    out = Path(cfg.out)
    ckpt_path = out / CHECKPOINT
    step, consumed, first_loss, last_loss, resumed_from = 0, 0, None, None, None
    if cfg.resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        _check_resumable(ckpt_path, state["config"], cfg)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        sampler.load_state_dict(state["sampler"])  # positions the next epoch pass after the consumed samples
        step, first_loss, last_loss = state["step"], state.get("first_loss"), state.get("last_loss")
        consumed = state["sampler"]["consumed"]
        resumed_from = step
        log(f"resuming {ckpt_path} at iteration {step} (epoch {sampler.epoch}, {consumed} samples into it)")
    else:
        sampler.set_epoch(0)
    epoch = sampler.epoch
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.csv"
    new_log = resumed_from is None or not log_path.exists()
    log_fh = open(log_path, "w" if new_log else "a", newline="")
    writer = csv.writer(log_fh)
    if new_log:
        writer.writerow(["step", "epoch", "loss", "lr", "seconds"])

    def checkpoint(done: bool) -> None:
        save_checkpoint(
            ckpt_path,
            {
                "version": CHECKPOINT_VERSION,
                "model_spec": spec.to_dict(),
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "sampler": sampler.state_dict(consumed),
                "step": step,
                "first_loss": first_loss,
                "last_loss": last_loss,
                "config": cfg.to_dict(),
                "data": {
                    "catalog": cat.path,
                    "source": ds.source,
                    "origin": source_origin(cat.config.source(ds.source)),  # refuses scoring on the same data
                    "noise": cfg.noise,
                    "features": params.to_dict(),
                    "samples": len(ds),
                },
                "done": done,
            },
        )

    limit = cfg.max_steps if cfg.max_steps is not None else math.inf
    t0 = time.perf_counter()
    seen = 0
    window: list[float] = []
    model.train()
    # One loader for the whole run (workers persist across epochs); each pass asks the sampler for its indices in
    # this process, so set_epoch and a resumed position take effect at the next pass.
    # On an object-store cache the shards of each pass's order are fetched ahead of the readers (epoch_sampler's
    # PrefetchSampler); the checkpoint's position still comes from `sampler` and the batches counted here.
    loader = make_loader(
        ds, cfg.batch_size, sampler, cfg.workers, pin=device.type == "cuda", persistent=True, kind=cfg.loader
    )
    try:
        while epoch < cfg.epochs and step < limit:
            # The sampler stands at (epoch, consumed): a loader pass yields exactly the rest of this epoch.
            for batch in loader:
                batch = to_device(batch, device)
                pred = gather_agents(model(batch), batch["agents_cell"])
                agents = eval_agents(batch) & batch["agents_selected"] if cfg.query is not None else None
                loss = prediction_loss(pred, batch, targets, agents)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                step += 1
                consumed += cfg.batch_size
                seen += cfg.batch_size
                value = float(loss.detach())
                if not math.isfinite(value):
                    raise FloatingPointError(f"training loss became {value} at iteration {step}")
                first_loss = value if first_loss is None else first_loss
                last_loss = value
                window.append(value)
                lr = sched.get_last_lr()[0]
                writer.writerow([step, epoch, f"{value:.6g}", f"{lr:.3g}", f"{time.perf_counter() - t0:.2f}"])
                if cfg.log_every and step % cfg.log_every == 0:
                    rate = seen / max(time.perf_counter() - t0, 1e-9)
                    log(
                        f"iteration {step} epoch {epoch}: loss {sum(window) / len(window):.4f} lr {lr:.3g} "
                        f"({rate:.1f} samples/s)"
                    )
                    window.clear()
                if step >= limit:
                    break
                if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                    checkpoint(done=False)
            if consumed >= sampler.per_rank:  # the epoch is complete
                epoch += 1
                consumed = 0
                sampler.set_epoch(epoch)
                if epoch < cfg.epochs and step < limit:
                    checkpoint(done=False)
        done = epoch >= cfg.epochs or step >= limit
        if seen or resumed_from is None:
            checkpoint(done=done)
    finally:
        log_fh.close()
        if hasattr(sampler, "stop"):
            sampler.stop()  # the prefetch thread, if one runs
        if hasattr(loader, "close"):
            loader.close()  # stops the workers
    seconds = time.perf_counter() - t0
    return TrainSummary(
        out=str(out),
        steps=step,
        epochs_done=epoch,
        first_loss=first_loss,
        last_loss=last_loss,
        seconds=seconds,
        samples_per_s=seen / seconds if seconds > 0 else 0.0,
        resumed_from=resumed_from,
        done=done,
    )
