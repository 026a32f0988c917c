"""The evaluation protocol: which agents are scored, over which future steps, and why the others are not.

Every real agent of an evaluated sample gets one status (pipelines/PROTOCOL.md holds the rules and their reasons):

- ``shared_cell``: it is not the agent nearest its output cell's centre (``cell_rank > 0``). The output grid holds
  one prediction per cell, so only the cell's owner has a prediction of its own; the others are neither trained,
  scored nor embedded (the hybrid's LSTM grid).
- ``short_future``: it owns its cell but has too few future steps for the protocol: under ``paper`` fewer than
  all H, under ``available`` none at all.
- ``scored``: everything else.

Protocols (``PROTOCOLS``): ``paper`` (the default, the paper's §4.2: "at an horizon of H = 50"): only agents
with all H future steps; AT, CT and ADE are means over the H steps and FDE the error at step H. ``available``
(lyftprep's earlier default): every cell owner with at least one future step; means over its available steps,
FDE at its last available one. Either way each agent's metrics are computed first and a subset's figure is the
mean over its agents.
"""

from __future__ import annotations

import os

import torch

from lyftprep.errors import BadInputError

PROTOCOLS = ("paper", "available")
DEFAULT_PROTOCOL = "paper"
# status codes (int8 in tensors) and their names in tables
PADDING, SCORED, SHARED_CELL, SHORT_FUTURE = -1, 0, 1, 2
ALLOW_FLAG = "--allow-train-source"
STATUS_NAMES = {SCORED: "scored", SHARED_CELL: "shared_cell", SHORT_FUTURE: "short_future"}


def check_protocol(protocol: str, where: str) -> str:
    """``protocol`` if it is one of ``PROTOCOLS`` (a bad value names ``where``)."""
    if protocol not in PROTOCOLS:
        raise BadInputError(where, f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    return protocol


def agent_status(batch: dict, protocol: str) -> torch.Tensor:
    """(B, A) int8 status of every agent slot of a collated batch (``PADDING`` for padding)."""
    avail = batch["targets_avail"]
    enough = avail.all(-1) if protocol == "paper" else avail.any(-1)
    owner = batch["agents_cell_rank"] == 0
    status = torch.where(enough, SCORED, SHORT_FUTURE)
    status = torch.where(owner, status, SHARED_CELL)
    return torch.where(batch["agents_mask"], status, PADDING).to(torch.int8)


def describe(protocol: str, horizon_steps: int, step_time_s: float) -> str:
    """One sentence for a report: what the metrics of ``protocol`` average, and over which agents."""
    h = f"H = {horizon_steps} future steps ({horizon_steps * step_time_s:g} s)"
    if protocol == "paper":
        rule = f"agents with all {h}; AT, CT, ADE averaged over the H steps, FDE at step H"
    else:
        rule = f"agents with at least one of the {h}; AT, CT, ADE averaged over its available steps, FDE at its last"
    return (
        f"Protocol `{protocol}`: {rule}; per agent, then the mean over agents. Only the agent nearest its output "
        "cell's centre is scored (cell_rank = 0): the others are counted as dropped (shared cell)."
    )


def source_origin(src) -> str:
    """What a catalog source's data is, whatever it is called: its store, or its synthetic seed (two synthetic
    sources with one seed share their first scenes)."""
    if src.synthetic is not None:
        return f"synthetic seed {src.synthetic.seed}"
    paths = [s if "://" in s else os.path.realpath(s) for s in src.stores]
    return f"store {', '.join(paths)}"


def refuse_training_source(trained: tuple[str, str, str | None], scored: tuple[str, str, str], allow: bool) -> None:
    """Raise when the scored source is the training one (same catalog and name, or the same data), unless ``allow``.

    ``trained`` / ``scored``: (catalog path, source name, :func:`source_origin`); an old checkpoint's origin may
    be None (then only the names count)."""
    if allow:
        return
    same_name = os.path.realpath(trained[0]) == os.path.realpath(scored[0]) and trained[1] == scored[1]
    same_data = trained[2] is not None and trained[2] == scored[2]
    if same_name or same_data:
        why = "it is the same source" if same_name else f"both read the same data ({scored[2]})"
        raise BadInputError(
            f"evaluation source '{scored[1]}' (catalog '{scored[0]}')",
            f"the model was trained on source '{trained[1]}' (catalog '{trained[0]}') and {why}: scoring it there "
            f"scores its training data. Name a validation source, or pass {ALLOW_FLAG} (a study: "
            "'evaluate: {allow_train_source: true}') to score it anyway",
        )


def scoring_source(config, trained: tuple[str, str, str | None], source: str | None, allow: bool) -> str:
    """The source of catalog ``config`` to score a model trained on ``trained`` on: ``source``, or else the
    catalog's only validation-split source (the training source itself only when ``allow``)."""
    if source is None:
        valid = [n for n, s in config.sources.items() if s.split == "validation"]
        if len(valid) == 1:
            source = valid[0]
        elif allow:
            source = trained[1]
        else:
            raise BadInputError(
                f"catalog '{config.path}'",
                f"{len(valid)} validation-split sources ({', '.join(valid) or 'none'}): name the source to score on "
                f"(--source, a study's evaluate.source); the model was trained on '{trained[1]}'",
            )
    refuse_training_source(trained, (config.path, source, source_origin(config.source(source))), allow)
    return source
