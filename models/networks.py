"""θ-conditioned actor and twin critic: plain MLPs on the normalised belief features (which
include θ mapped to [-1, 1]), so one network pair serves the whole prior box."""

from __future__ import annotations

import torch
from torch import nn


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """features (..., F) -> action (..., 2) in [-1, 1].

    a = tanh(m) · sigmoid(g): a direction-and-speed head m and a scalar gate g. Stopping
    (‖a‖ ≤ 0.1) is then one output going low, instead of two outputs having to land together
    in a small disc, which is what makes the stop learnable by regression and by TD3 alike.
    The initial gate and forward output are biased towards moving forwards.
    """

    def __init__(self, feature_dim: int, hidden: tuple[int, ...] = (256, 256), action_dim: int = 2):
        super().__init__()
        self.net = mlp([feature_dim, *hidden, action_dim + 1])
        with torch.no_grad():
            self.net[-1].bias[0] = 0.5
            self.net[-1].bias[-1] = 2.0

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        move, gate_logit = self.parts(features)
        return move * torch.sigmoid(gate_logit).unsqueeze(-1)

    def forward_split(self, belief_part: torch.Tensor, theta_unit: torch.Tensor) -> torch.Tensor:
        """forward(cat(belief_part, theta_unit)) without building the concatenation.

        θ is the same for every particle and time step of a trial, so its share of the first
        layer, W_θ θ + b, is one bias per trial (theta_unit broadcastable to belief_part's batch).
        """
        first = self.net[0]
        k = belief_part.shape[-1]
        bias = theta_unit @ first.weight[:, k:].T + first.bias  # (..., hidden) per trial
        hidden = belief_part @ first.weight[:, :k].T + bias
        out = self.net[1:](hidden)
        return torch.tanh(out[..., :-1]) * torch.sigmoid(out[..., -1]).unsqueeze(-1)

    def parts(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(move (..., 2) in [-1, 1], gate logit (...)): a = move · sigmoid(gate)."""
        out = self.net(features)
        return torch.tanh(out[..., :-1]), out[..., -1]


class Critic(nn.Module):
    """Twin Q networks (TD3): (features (..., F), action (..., 2)) -> (Q1, Q2), each (...)."""

    def __init__(self, feature_dim: int, hidden: tuple[int, ...] = (256, 256), action_dim: int = 2):
        super().__init__()
        self.q1 = mlp([feature_dim + action_dim, *hidden, 1])
        self.q2 = mlp([feature_dim + action_dim, *hidden, 1])

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat((features, action), -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q1_only(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.q1(torch.cat((features, action), -1)).squeeze(-1)
