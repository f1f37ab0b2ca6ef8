"""The Section 3.4 learned-weight loss against its formula on hand-made tensors."""

from __future__ import annotations

import math

import pytest
import torch

from models.pose_loss import (
    LearnedWeightPoseLoss,
    orientation_error_deg,
    pose_errors,
    position_error,
    wrap_angle,
)


def test_wrap_angle_range_and_values() -> None:
    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0, 2 * math.pi])
    w = wrap_angle(a)
    expected = torch.tensor([0.0, math.pi, math.pi, -math.pi / 2, math.pi / 2, 7.0 - 2 * math.pi, 0.0])
    torch.testing.assert_close(w.abs(), expected.abs(), atol=1e-6, rtol=0)
    assert torch.all(w <= math.pi + 1e-6) and torch.all(w >= -math.pi - 1e-6)


def test_loss_equals_the_formula_at_the_paper_initial_values() -> None:
    pred = torch.tensor([[1.0, 2.0, 0.1], [0.5, -1.0, -0.3]])
    true = torch.tensor([[1.5, 1.0, 0.0], [0.0, -1.5, 0.2]])
    loss = LearnedWeightPoseLoss(0.0, 0.0, -2.0)(pred, true)
    # mean |dx| = 0.5, mean |dy| = 0.75, mean |dtheta| = (0.1 + 0.5) / 2 = 0.3
    expected = math.exp(0) * 0.5 + 0 + math.exp(0) * 0.75 + 0 + math.exp(2.0) * 0.3 - 2.0
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_loss_with_other_weights() -> None:
    pred, true = torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[2.0, -1.0, 0.5]])
    loss = LearnedWeightPoseLoss(0.3, -0.7, 1.1)(pred, true)
    expected = math.exp(-0.3) * 2 + 0.3 + math.exp(0.7) * 1 - 0.7 + math.exp(-1.1) * 0.5 + 1.1
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_heading_error_wraps_across_pi() -> None:
    eps = 0.01
    pred = torch.tensor([[0.0, 0.0, math.pi - eps], [0.0, 0.0, -math.pi + eps]])
    true = torch.tensor([[0.0, 0.0, -math.pi + eps], [0.0, 0.0, math.pi - eps]])
    _, _, dtheta = pose_errors(pred, true)
    torch.testing.assert_close(dtheta, torch.full((2,), 2 * eps), atol=1e-5, rtol=0)
    loss = LearnedWeightPoseLoss(0.0, 0.0, -2.0)(pred, true)
    assert loss.item() == pytest.approx(math.exp(2.0) * 2 * eps - 2.0, abs=1e-4)
    torch.testing.assert_close(orientation_error_deg(pred, true), torch.full((2,), math.degrees(2 * eps)),
                               atol=1e-3, rtol=0)


def test_gradient_reaches_the_weights_and_the_prediction() -> None:
    loss_fn = LearnedWeightPoseLoss()
    pred = torch.tensor([[1.0, 1.0, 3.0]], requires_grad=True)
    true = torch.tensor([[0.0, 0.0, -3.0]])
    loss_fn(pred, true).backward()
    # d/d alpha = 1 - e^-alpha |dx| = 1 - 1 = 0 at alpha = 0, |dx| = 1
    assert float(loss_fn.alpha.grad) == pytest.approx(0.0, abs=1e-6)
    # heading: wrap(3 - (-3)) = 6 - 2 pi < 0, so increasing theta^ lowers the error: gradient -e^2
    assert float(pred.grad[0, 2]) == pytest.approx(-math.exp(2.0), rel=1e-5)
    assert loss_fn.weights() == {"alpha": 0.0, "beta": 0.0, "gamma": -2.0}


def test_position_error_is_euclidean() -> None:
    assert position_error(torch.tensor([[3.0, 4.0, 0.0]]), torch.zeros(1, 3)).item() == pytest.approx(5.0)
