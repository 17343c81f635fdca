"""Several independently trained actors of one recipe, used together.

Two networks trained from different seeds reach the same return yet act differently where the
reward barely cares (mostly in turning), so a fit with one network answers for that network. An
ensemble version holds K members; the inverse treats a recorded action as another network's
(see docs/design/ensemble-likelihood.md): around the members' mean action, with the members'
spread added to the motor noise, per action channel, so steps where rational policies disagree
weigh little.

    members_actions = ensemble.members_split(belief_part, θ_unit)   # (K, ..., 2)
    mean, spread = action_moments(members_actions)                  # (..., 2) each

`ActorEnsemble` offers the calls the likelihood and the particle filter make of an `Actor`
(forward, forward_split, forward_grouped, projected), each member's result stacked on a new
leading dimension; `forward` is the members' mean action, a policy like any actor's.
"""

from __future__ import annotations

import torch
from torch import nn

from models.agent.networks import Actor
from models.task.env import FireflyEnv, Policy


class ActorEnsemble(nn.Module):
    """K ≥ 2 actors of one architecture. Calls return (K, ..., 2) stacks, except `forward`."""

    def __init__(self, members: list[Actor]):
        super().__init__()
        if len(members) < 2:
            raise ValueError("an ensemble needs at least 2 members")
        self.members = nn.ModuleList(members)

    @property
    def size(self) -> int:
        return len(self.members)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """The members' mean action (..., 2): the ensemble as one policy."""
        return torch.stack([m(features) for m in self.members]).mean(0)

    def members_forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(features) for m in self.members])

    def forward_split(self, belief_part: torch.Tensor, theta_unit: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.forward_split(belief_part, theta_unit) for m in self.members])

    def forward_grouped(self, belief_part: torch.Tensor, theta_unit: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.forward_grouped(belief_part, theta_unit) for m in self.members])

    def projected(self, belief_rows: torch.Tensor, theta_unit: torch.Tensor, rank: int) -> ActorEnsemble:
        return ActorEnsemble([m.projected(belief_rows, theta_unit, rank) for m in self.members])


def spread_factor(size: int) -> float:
    """(1 + 1/K): the members' sample variance s² (K − 1 in its denominator) times this is the
    variance of another network's action around the members' mean, under a Gaussian spread of
    networks (the predictive variance of a new draw given K)."""
    return 1.0 + 1.0 / size


def action_moments(stacked: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The members' mean action and another network's variance around it, per channel, from the
    members' actions stacked (K, ..., 2): (..., 2) each."""
    k = stacked.shape[0]
    mean = stacked.mean(0)
    return mean, stacked.var(0, correction=1) * spread_factor(k)


def model_policy(
    actor: Actor | ActorEnsemble, motor_noise: torch.Tensor, generator: torch.Generator | None = None
) -> Policy:
    """The inverse's own model of the agent as a policy to simulate with: the mean action plus a
    Gaussian of std σ_a per channel (motor_noise (2,)), and with an ensemble the members' spread
    added to its variance (see action_moments): what the likelihood says an agent does."""

    def policy(env: FireflyEnv) -> torch.Tensor:
        features = env.features()
        if isinstance(actor, ActorEnsemble):
            mean, spread = action_moments(actor.members_forward(features))
            std = torch.sqrt(motor_noise.to(mean.dtype) ** 2 + spread)
        else:
            mean = actor(features)
            std = motor_noise.to(mean.dtype).expand_as(mean)
        return mean + std * torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)

    return policy
