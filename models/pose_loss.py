"""The learned-weight pose loss of Section 3.4 (the loss printed before Table 3-1).

For a batch of planar poses ``(x, y, theta)`` the dissertation trains with

    L = e^-alpha |x^ - x| + alpha + e^-beta |y^ - y| + beta + e^-gamma |theta^ - theta| + gamma,

where ``alpha, beta, gamma`` are trained jointly with the network (initialised 0, 0, -2).
Each absolute error is averaged over the batch. Heading is an angle on the circle, so the
heading term uses the wrapped difference ``wrap(theta^ - theta)`` in ``(-pi, pi]``: a
prediction of ``pi - 0.01`` for a true ``-pi + 0.01`` costs 0.02 rad, not 2 pi - 0.02.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def wrap_angle(angle: Tensor) -> Tensor:
    """``angle`` mapped to ``(-pi, pi]`` (differentiable everywhere but at the cut)."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def pose_errors(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-sample ``|x^ - x|``, ``|y^ - y|`` and ``|wrap(theta^ - theta)|`` for ``(B, 3)`` poses."""
    dx = (pred[:, 0] - target[:, 0]).abs()
    dy = (pred[:, 1] - target[:, 1]).abs()
    dtheta = wrap_angle(pred[:, 2] - target[:, 2]).abs()
    return dx, dy, dtheta


class LearnedWeightPoseLoss(nn.Module):
    """Section 3.4's loss with its three homoscedastic weights as trainable parameters.

    The dissertation declares ``alpha, beta, gamma`` positive yet starts ``gamma`` at -2;
    we leave them unconstrained (see docs/deviations/ch3_localizer.md).
    """

    def __init__(self, alpha0: float = 0.0, beta0: float = 0.0, gamma0: float = -2.0) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(float(alpha0)))
        self.beta = nn.Parameter(torch.tensor(float(beta0)))
        self.gamma = nn.Parameter(torch.tensor(float(gamma0)))

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        """The scalar loss for predicted and true ``(B, 3)`` poses (m, m, rad)."""
        dx, dy, dtheta = pose_errors(pred, target)
        return (torch.exp(-self.alpha) * dx.mean() + self.alpha
                + torch.exp(-self.beta) * dy.mean() + self.beta
                + torch.exp(-self.gamma) * dtheta.mean() + self.gamma)

    def weights(self) -> dict[str, float]:
        """Current ``alpha, beta, gamma`` as floats (for logging)."""
        return {"alpha": self.alpha.item(), "beta": self.beta.item(), "gamma": self.gamma.item()}


def position_error(pred: Tensor, target: Tensor) -> Tensor:
    """Euclidean planar position error per sample (m)."""
    return torch.hypot(pred[:, 0] - target[:, 0], pred[:, 1] - target[:, 1])


def orientation_error_deg(pred: Tensor, target: Tensor) -> Tensor:
    """Wrapped absolute heading error per sample (degrees)."""
    return wrap_angle(pred[:, 2] - target[:, 2]).abs() * (180.0 / math.pi)
