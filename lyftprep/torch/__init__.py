"""lyftprep.torch: the consumer side (the only part of lyftprep that imports torch).

``ShardDataset`` / ``collate`` / ``EpochSampler`` feed the study's three models (``models``), trained with the
Laplace KL loss and scored with AT, CT, ADE, FDE (``loss``) by ``train`` / ``evaluate`` under an evaluation
protocol (``protocol``: which agents and steps are scored; pipelines/PROTOCOL.md); ``report`` makes the
study's tables and plots, ``study`` runs the whole declared experiment (``pipelines/study.yaml``).
"""

from lyftprep.torch.dataset import ShardDataset, collate
from lyftprep.torch.loss import LaplaceTargets, agent_errors, laplace_kl, prediction_loss
from lyftprep.torch.models import (
    DisplacementComposer,
    InputComposer,
    ModelSpec,
    MotionModel,
    build_model,
    compose_labels,
    gather_agents,
)
from lyftprep.torch.sampler import EpochSampler

__all__ = [
    "DisplacementComposer",
    "EpochSampler",
    "InputComposer",
    "LaplaceTargets",
    "ModelSpec",
    "MotionModel",
    "ShardDataset",
    "agent_errors",
    "build_model",
    "collate",
    "compose_labels",
    "gather_agents",
    "laplace_kl",
    "prediction_loss",
]
