"""The study's Laplace KL loss on along-/cross-track errors, and its metrics (AT, CT, ADE, FDE).

Errors ``e = predicted − true`` future offsets (BEV metres) are projected on the ground-truth heading
``targets_yaw`` of each future step: AT = e · (cos ψ, sin ψ), CT = e · (−sin ψ, cos ψ). The ground truth is
Laplace(0, b) with b = α t + β (t = (k + 1) step_time, seconds; α, β per direction, hyper-parameters); the model
predicts Laplace(ê, b̂). Loss per direction (closed form, checked against a numerical integral in the tests):

    KL(Laplace(0, b) ‖ Laplace(ê, b̂)) = log(b̂ / b) + (b exp(−|ê| / b) + |ê|) / b̂ − 1

summed over AT and CT, averaged over the available (agent, step) pairs of the agents that own their cell (training
uses every available step, whatever the evaluation protocol). Metrics (per agent, over the steps it is scored on,
then averaged over agents): AT and CT the mean absolute projected errors, ADE the mean Euclidean error, FDE the
Euclidean error at the last scored step. Which agents and steps are scored is the evaluation protocol's
(:mod:`lyftprep.torch.protocol`: by default all H steps, so FDE is at step H).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

MIN_SCALE_M = 1e-3


@dataclass(frozen=True)
class LaplaceTargets:
    """b = α t + β per direction (metres per second, metres). Defaults: a few decimetres at 1 s, ~1.5 m AT at 5 s."""

    alpha_at: float = 0.3
    beta_at: float = 0.05
    alpha_ct: float = 0.1
    beta_ct: float = 0.05
    step_time_s: float = 0.1

    def diversities(self, future_steps: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(F,) ground-truth b_AT, b_CT for steps t + 1 … t + F."""
        t = (torch.arange(future_steps, dtype=torch.float32, device=device) + 1) * self.step_time_s
        return self.alpha_at * t + self.beta_at, self.alpha_ct * t + self.beta_ct


def positive_scale(raw: torch.Tensor) -> torch.Tensor:
    """The predicted diversity b̂ > 0 from a raw output (softplus, floored: no exp overflow, no zero)."""
    return F.softplus(raw) + MIN_SCALE_M


def laplace_kl(e_hat: torch.Tensor, b_hat: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """KL(Laplace(0, b) ‖ Laplace(ê, b̂)), element-wise."""
    a = e_hat.abs()
    return torch.log(b_hat / b) + (b * torch.exp(-a / b) + a) / b_hat - 1.0


def project_errors(err_xy: torch.Tensor, yaw_rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(…, 2) BEV errors and (…) headings → along-track and cross-track components."""
    c, s = torch.cos(yaw_rad), torch.sin(yaw_rad)
    at = err_xy[..., 0] * c + err_xy[..., 1] * s
    ct = -err_xy[..., 0] * s + err_xy[..., 1] * c
    return at, ct


def eval_agents(batch: dict) -> torch.Tensor:
    """(B, A) agents the loss is taken over: real (not padding), owning their cell (the grid has one prediction per
    cell) and with at least one available future step (the ``available`` protocol's scored agents)."""
    return batch["agents_mask"] & (batch["agents_cell_rank"] == 0) & batch["targets_avail"].any(-1)


def prediction_loss(
    agent_pred: torch.Tensor, batch: dict, targets: LaplaceTargets, agents: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean KL (AT + CT) over available steps of ``agents`` (default :func:`eval_agents`).

    ``agent_pred`` (B, A, F, 4): (Δx, Δy, raw b_AT, raw b_CT) per agent and step (``models.gather_agents``).
    A batch with no scored agent gives a zero that still carries the graph.
    """
    if agents is None:
        agents = eval_agents(batch)
    avail = batch["targets_avail"] & agents[..., None]  # (B, A, F)
    e_at, e_ct = project_errors(agent_pred[..., :2] - batch["targets"], batch["targets_yaw"])
    b_at, b_ct = targets.diversities(agent_pred.shape[2], device=agent_pred.device)
    kl = laplace_kl(e_at, positive_scale(agent_pred[..., 2]), b_at) + laplace_kl(
        e_ct, positive_scale(agent_pred[..., 3]), b_ct
    )
    n = avail.sum()
    return torch.where(avail, kl, torch.zeros_like(kl)).sum() / n.clamp(min=1)


def agent_errors(pred_xy: torch.Tensor, targets_xy: torch.Tensor, yaw_rad: torch.Tensor, avail: torch.Tensor) -> dict:
    """Per-agent metrics over the steps marked in ``avail``: (N, F, 2), (N, F, 2), (N, F), (N, F) → dict of (N,)
    tensors ``at``, ``ct``, ``ade``, ``fde`` (metres; FDE at the last marked step) and ``steps`` (marked steps).
    Agents with none: NaN."""
    err = pred_xy - targets_xy
    e_at, e_ct = project_errors(err, yaw_rad)
    dist = torch.linalg.vector_norm(err, dim=-1)
    w = avail.to(err.dtype)
    steps = w.sum(-1)
    denom = torch.where(steps > 0, steps, torch.full_like(steps, float("nan")))
    last = (avail * torch.arange(1, avail.shape[-1] + 1, device=avail.device)).argmax(-1)
    fde = dist.gather(-1, last[:, None])[:, 0]
    return {
        "at": (e_at.abs() * w).sum(-1) / denom,
        "ct": (e_ct.abs() * w).sum(-1) / denom,
        "ade": (dist * w).sum(-1) / denom,
        "fde": torch.where(steps > 0, fde, torch.full_like(fde, float("nan"))),
        "steps": steps,
    }
