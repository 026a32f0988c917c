"""``lyftprep train``: train one of the study's models on a catalog's shards, or run the whole study.

torch is imported only when the command runs, so the rest of the CLI works without the ``torch`` extra.
"""

from __future__ import annotations

import argparse

from lyftprep.cli.common import SHARED, add_noise_option, add_shared_option
from lyftprep.errors import BadInputError

# flag → TrainConfig field (flags left out keep the config file's value, or the default); --catalog and --cache
# (TrainConfig's catalog and cache) are the shared options, accepted before or after `train` too.
_FLAGS = (
    ("--source", "source", str, "catalog source to train on (default: the only one)"),
    ("--noise", "noise", str, "noise setting of the training identities (default: none, as the study)"),
    ("--model", "inputs", str, "trackfree | trackbased | hybrid"),
    ("--query", "query", str, "train on samples holding an agent matching this agent-index filter"),
    ("--backbone", "backbone", str, "resnet50 (the study) | tiny (CPU)"),
    ("--width", "width", int, "tiny backbone width"),
    ("--blocks", "blocks", int, "tiny backbone residual blocks"),
    ("--batch-size", "batch_size", int, "samples per iteration (study: 4)"),
    ("--epochs", "epochs", int, "epochs (study: 2)"),
    ("--max-steps", "max_steps", int, "stop after this many iterations in all"),
    ("--lr", "lr", float, "Adam learning rate (study: 1e-4)"),
    ("--lr-decay", "lr_decay", float, "learning-rate factor (study: 0.9) ..."),
    ("--lr-decay-every", "lr_decay_every", int, "... every this many iterations (study: 200000)"),
    ("--seed", "seed", int, "initialisation and shuffling seed"),
    ("--workers", "workers", int, "loader worker processes (0: load in this process)"),
    ("--loader", "loader", str, "with workers: shard (shared-memory slots, default) | torch (DataLoader)"),
    ("--threads", "threads", int, "torch threads"),
    ("--device", "device", str, "auto | cpu | cuda | cuda:N"),
    ("--checkpoint-every", "checkpoint_every", int, "iterations between checkpoints"),
    ("--log-every", "log_every", int, "iterations between log lines"),
    ("--out", "out", str, "run folder (checkpoint last.pt, train_log.csv); rerunning resumes"),
)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "train",
        help="train a model (track-free, track-based, hybrid) or run the whole study (--study)",
        description="Train one of the study's models; a rerun with the same --out resumes from its last checkpoint "
        "(weights, optimizer, schedule and the position in the epoch). With --study, run a declared study: build, "
        "train every model, evaluate under every noise setting and subset, report.",
    )
    p.add_argument("--config", metavar="FILE", help="YAML training options (a mapping, or under 'train:'); flags win")
    p.add_argument("--study", metavar="FILE", help="run the declared study (e.g. pipelines/study.yaml)")
    p.add_argument("--small", action="store_true", help="with --study: its small variant (minutes on a CPU)")
    add_shared_option(p, "catalog", None, "catalog file (default: ./catalog.yaml)")
    add_shared_option(p, "cache", None)
    for flag, dest, kind, text in _FLAGS:
        if flag == "--noise":
            add_noise_option(p, many=False, dest=f"opt_{dest}", help=text)
        else:
            p.add_argument(flag, dest=f"opt_{dest}", metavar=dest.upper(), type=kind, default=None, help=text)
    p.add_argument(
        "--compact", action="store_true", default=None, help="load the compact form (composed on the device)"
    )
    p.add_argument("--no-resume", action="store_true", help="start afresh even if the run folder has a checkpoint")
    return p


def _options(args: argparse.Namespace) -> dict:
    """The TrainConfig fields the command line gives (flags left out are absent)."""
    given = {d: getattr(args, f"opt_{d}") for _, d, _, _ in _FLAGS}
    given.update({name: getattr(args, name) for name in SHARED})
    return {k: v for k, v in given.items() if v is not None}


def run(args: argparse.Namespace) -> int:
    if args.study:
        given = _options(args)
        if args.config or given:
            raise BadInputError("lyftprep train --study", "takes no other training options (they live in the study)")
        from lyftprep.torch.study import load_study, run_study

        run_study(load_study(args.study, small=args.small))
        return 0
    if args.small:
        raise BadInputError("lyftprep train --small", "--small goes with --study FILE")
    from lyftprep.torch.config import TrainConfig, load_train_config
    from lyftprep.torch.train import train

    cfg = load_train_config(args.config) if args.config else TrainConfig()
    updates = _options(args)
    if args.compact:
        updates["compact"] = True
    if args.no_resume:
        updates["resume"] = False
    cfg = cfg.replace(**updates)
    s = train(cfg)
    state = "finished" if s.done else "stopped"
    first = "–" if s.first_loss is None else f"{s.first_loss:.4f}"
    last = "–" if s.last_loss is None else f"{s.last_loss:.4f}"
    print(
        f"{state}: {s.steps} iterations, {s.epochs_done} epoch(s), loss {first} → {last}, "
        f"{s.samples_per_s:.1f} samples/s; checkpoint {s.out}/last.pt"
    )
    return 0
