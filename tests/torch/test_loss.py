"""Loss and metrics against hand-computed values; the KL closed form against a numerical integral."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate

from lyftprep.torch.loss import (
    LaplaceTargets,
    agent_errors,
    eval_agents,
    laplace_kl,
    positive_scale,
    prediction_loss,
    project_errors,
)


def _laplace_logpdf(x: float, mu: float, b: float) -> float:
    return -abs(x - mu) / b - math.log(2 * b)


@pytest.mark.parametrize(
    ("e_hat", "b_hat", "b"),
    [(0.0, 1.0, 1.0), (0.0, 2.0, 0.5), (0.7, 0.3, 0.2), (-1.5, 1.2, 0.8), (3.0, 0.5, 1.7), (0.05, 0.1, 2.0)],
)
def test_kl_closed_form_matches_the_integral(e_hat, b_hat, b):
    def integrand(x):  # p(x) (log p(x) − log q(x)), in logs so the tails do not underflow
        log_p = _laplace_logpdf(x, 0.0, b)
        return math.exp(log_p) * (log_p - _laplace_logpdf(x, e_hat, b_hat))

    lo, hi = min(0.0, e_hat), max(0.0, e_hat)
    parts = [(-math.inf, lo), (lo, hi), (hi, math.inf)]
    numeric = sum(integrate.quad(integrand, a, c, limit=200)[0] for a, c in parts if a < c)
    f64 = torch.float64
    closed = float(
        laplace_kl(torch.tensor(e_hat, dtype=f64), torch.tensor(b_hat, dtype=f64), torch.tensor(b, dtype=f64))
    )
    assert closed == pytest.approx(numeric, rel=1e-7, abs=1e-9)


def test_kl_is_zero_only_at_the_truth():
    b = torch.tensor(0.7)
    assert float(laplace_kl(torch.tensor(0.0), b, b)) == pytest.approx(0.0, abs=1e-7)
    grid = torch.linspace(-2, 2, 41)
    vals = laplace_kl(grid[:, None], torch.linspace(0.1, 2, 20)[None, :], b)
    assert bool((vals >= -1e-7).all())


def test_diversities_are_linear_in_time():
    t = LaplaceTargets(alpha_at=0.5, beta_at=0.1, alpha_ct=0.2, beta_ct=0.05, step_time_s=0.1)
    b_at, b_ct = t.diversities(3)
    np.testing.assert_allclose(b_at.numpy(), [0.15, 0.2, 0.25], rtol=1e-6)
    np.testing.assert_allclose(b_ct.numpy(), [0.07, 0.09, 0.11], rtol=1e-6)


def test_positive_scale():
    raw = torch.tensor([-100.0, 0.0, 100.0])
    b = positive_scale(raw)
    assert bool((b > 0).all()) and float(b[1]) == pytest.approx(math.log(2) + 1e-3)
    assert float(b[2]) == pytest.approx(100.001)


def test_projection_on_the_true_heading():
    err = torch.tensor([[1.0, 2.0], [1.0, 2.0], [3.0, -4.0]])
    yaw = torch.tensor([0.0, math.pi / 2, math.pi])
    at, ct = project_errors(err, yaw)
    np.testing.assert_allclose(at.numpy(), [1.0, 2.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(ct.numpy(), [2.0, -1.0, 4.0], atol=1e-6)


def test_agent_metrics_by_hand():
    # agent 0: heading +x, errors (3, 4) at step 0, (0, 1) at step 1, step 2 unavailable
    # agent 1: heading +y, error (1, 0) at step 0 only (then unavailable)
    # agent 2: nothing available
    pred = torch.zeros(3, 3, 2)
    tgt = torch.zeros(3, 3, 2)
    pred[0, 0] = torch.tensor([3.0, 4.0])
    pred[0, 1] = torch.tensor([0.0, 1.0])
    pred[0, 2] = torch.tensor([100.0, 100.0])  # unavailable: must not count
    pred[1, 0] = torch.tensor([1.0, 0.0])
    yaw = torch.zeros(3, 3)
    yaw[1] = math.pi / 2
    avail = torch.tensor([[True, True, False], [True, False, False], [False, False, False]])
    m = agent_errors(pred, tgt, yaw, avail)
    np.testing.assert_allclose(m["ade"][:2].numpy(), [(5.0 + 1.0) / 2, 1.0], rtol=1e-6)
    np.testing.assert_allclose(m["fde"][:2].numpy(), [1.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(m["at"][:2].numpy(), [(3.0 + 0.0) / 2, 0.0], atol=1e-6)
    np.testing.assert_allclose(m["ct"][:2].numpy(), [(4.0 + 1.0) / 2, 1.0], atol=1e-6)
    assert m["steps"].tolist() == [2.0, 1.0, 0.0]
    assert all(math.isnan(float(m[k][2])) for k in ("at", "ct", "ade", "fde"))


def _batch(targets, yaw, avail, rank, mask):
    return {
        "targets": targets,
        "targets_yaw": yaw,
        "targets_avail": avail,
        "agents_cell_rank": rank,
        "agents_mask": mask,
    }


def test_prediction_loss_by_hand():
    # one sample, three agents, two steps; agent 1 shares a cell (rank 1), agent 2 is padding
    targets = torch.zeros(1, 3, 2, 2)
    yaw = torch.zeros(1, 3, 2)
    avail = torch.tensor([[[True, False], [True, True], [True, True]]])
    rank = torch.tensor([[0, 1, 0]])
    mask = torch.tensor([[True, True, False]])
    batch = _batch(targets, yaw, avail, rank, mask)
    assert eval_agents(batch).tolist() == [[True, False, False]]
    pred = torch.zeros(1, 3, 2, 4)
    pred[0, 0, 0, :2] = torch.tensor([0.5, -0.2])  # AT error 0.5, CT error -0.2
    raw_at, raw_ct = 0.3, -0.4
    pred[0, 0, 0, 2], pred[0, 0, 0, 3] = raw_at, raw_ct
    pred[0, 1:] = 50.0  # not scored
    t = LaplaceTargets(alpha_at=1.0, beta_at=0.1, alpha_ct=0.5, beta_ct=0.2, step_time_s=0.1)
    b_at, b_ct = 1.0 * 0.1 + 0.1, 0.5 * 0.1 + 0.2
    bh_at, bh_ct = math.log1p(math.exp(raw_at)) + 1e-3, math.log1p(math.exp(raw_ct)) + 1e-3

    def kl(e, bh, b):
        return math.log(bh / b) + (b * math.exp(-abs(e) / b) + abs(e)) / bh - 1

    expect = kl(0.5, bh_at, b_at) + kl(-0.2, bh_ct, b_ct)
    assert float(prediction_loss(pred, batch, t)) == pytest.approx(expect, rel=1e-5)


def test_prediction_loss_without_agents_is_zero_with_a_graph():
    pred = torch.zeros(1, 1, 2, 4, requires_grad=True)
    batch = _batch(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2), torch.zeros(1, 1, 2, dtype=torch.bool),
                   torch.zeros(1, 1, dtype=torch.int64), torch.ones(1, 1, dtype=torch.bool))  # fmt: skip
    loss = prediction_loss(pred, batch, LaplaceTargets())
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert pred.grad is not None
