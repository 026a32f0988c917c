"""Training configuration: one typed record, read from a YAML mapping (``train:`` of a config file) and flags.

Errors name the file and the key at fault (:class:`~lyftprep.errors.BadInputError`, CLI exit 2).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from lyftprep.errors import BadInputError


@dataclass(frozen=True)
class TrainConfig:
    """Defaults are the study's (ResNet-50, batch 4, 2 epochs, Adam 1e-4 × 0.9 every 200 k iterations)."""

    out: str = "runs/model"  # run folder: checkpoints, log
    catalog: str = "catalog.yaml"
    cache: str | None = None
    source: str | None = None
    noise: str = "none"  # the identities the model is trained on (the study: the dataset's)
    inputs: str = "trackfree"
    compact: bool = False  # load the compact form (any inputs), compose the image on the model's device
    query: str | None = None  # train only on samples holding a matching agent; loss on those agents
    backbone: str = "resnet50"
    width: int = 32
    blocks: int = 2
    head_channels: int = 256
    lstm_hidden: int = 64
    batch_size: int = 4
    epochs: int = 2
    max_steps: int | None = None  # stop after this many iterations in all (small runs)
    lr: float = 1e-4
    lr_decay: float = 0.9
    lr_decay_every: int = 200_000
    alpha_at: float = 0.3
    beta_at: float = 0.05
    alpha_ct: float = 0.1
    beta_ct: float = 0.05
    seed: int = 0
    workers: int = 0
    loader: str = "shard"  # with workers: shard (shared-memory slots) | torch (DataLoader)
    threads: int | None = None  # this process's thread pools: torch, OpenCV, BLAS (None: their defaults)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    checkpoint_every: int = 500
    log_every: int = 50
    resume: bool = True

    def replace(self, **kw: Any) -> TrainConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_DEFAULTS = TrainConfig()


def _coerce(where: str, key: str, value: Any) -> Any:
    default = getattr(_DEFAULTS, key)
    ftype = str(_FIELDS[key].type)
    if value is None:
        if "None" in ftype:
            return None
        raise BadInputError(where, f"key '{key}': a value is required")
    if isinstance(default, bool) or ftype == "bool":
        if not isinstance(value, bool):
            raise BadInputError(where, f"key '{key}': expected true or false, got {value!r}")
        return value
    if ftype.startswith("int") or isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadInputError(where, f"key '{key}': expected an integer, got {value!r}")
        if value < 0:
            raise BadInputError(where, f"key '{key}': must be >= 0, got {value}")
        return value
    if ftype.startswith("float") or isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise BadInputError(where, f"key '{key}': expected a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise BadInputError(where, f"key '{key}': expected a string, got {value!r}")
    return value


def config_from_mapping(obj: Any, where: str, base: TrainConfig | None = None) -> TrainConfig:
    """A ``TrainConfig`` from a mapping (unknown keys and bad types are named)."""
    base = base or _DEFAULTS
    if obj is None:
        return base
    if not isinstance(obj, dict):
        raise BadInputError(where, f"expected a mapping of training options, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(_FIELDS))
    if unknown:
        raise BadInputError(where, f"unknown key '{unknown[0]}'; allowed: {', '.join(sorted(_FIELDS))}")
    return base.replace(**{k: _coerce(where, k, v) for k, v in obj.items()})


def read_yaml(path: str | Path) -> Any:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise BadInputError(f"file '{path}'", f"cannot read it: {exc.strerror or exc}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BadInputError(f"file '{path}'", f"not valid YAML: {str(exc).splitlines()[0]}") from None


def load_train_config(path: str | Path) -> TrainConfig:
    """Read a training config file: either a mapping of options or one under a top-level ``train:`` key.
    Relative ``catalog`` and ``out`` paths are relative to the file."""
    doc = read_yaml(path)
    if isinstance(doc, dict) and "train" in doc:
        doc = doc["train"]
    cfg = config_from_mapping(doc, f"config '{path}'")
    base = Path(path).resolve().parent
    updates = {}
    for key in ("catalog", "out"):
        value = getattr(cfg, key)
        if isinstance(doc, dict) and key in doc and not Path(value).is_absolute():
            updates[key] = str(base / value)
    return cfg.replace(**updates)
