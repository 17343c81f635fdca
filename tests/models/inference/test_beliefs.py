"""The agent's beliefs per time step under θ̂, averaged over the posterior of its observations."""

import pytest
import torch

from models.agent.bundle import load_bundle
from models.data.trials import from_rollout
from models.inference.beliefs import BELIEF_COLUMNS, posterior_beliefs
from models.inference.policy import PolicyModel
from models.task.env import rollout, sample_starts

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_beliefs_follow_the_agent_and_their_spread_shrinks_with_trustworthy_observations():
    """An agent that believes a lower forward gain than the world's: with little sensory noise its
    posterior belief follows the observed speed and tracks the true position, and its spread across
    the draws is small; with much more it trusts its own model, drifts, and spreads wider. One row
    per recorded step."""
    ens = load_bundle("default")
    spec = ens.spec
    out = {}
    for label, obs_noise in (("sharp", 0.04), ("vague", 1.0)):
        theta = spec.theta_vector({"gain_v": 1.4, "obs_noise_v": obs_noise, "obs_noise_w": 0.6 * obs_noise})
        gen = torch.Generator().manual_seed(3)
        run = rollout(
            spec,
            ens.policy(),
            theta.expand(6, -1).clone(),
            sample_starts(spec, 6, gen),
            gen,
            action_noise=0.05,
            record=True,
        )
        trials = from_rollout(run.states, run.actions, run.steps, run.stopped)
        table = posterior_beliefs(
            PolicyModel(spec, ens.actor, spec.world.dt),
            trials,
            theta,
            torch.tensor(0.05),
            particles=32,
            generator=torch.Generator().manual_seed(4),
        )
        assert list(table) == list(BELIEF_COLUMNS) and all(len(v) == int(trials.mask.sum()) for v in table.values())
        true_px = trials.states[..., 0][trials.mask].double().numpy()
        out[label] = (abs(table["believed_px"] - true_px).mean(), table["spread_v"].mean(), table)
    assert out["sharp"][0] < 0.5 * out["vague"][0]
    assert out["sharp"][1] < out["vague"][1]
    table = out["sharp"][2]
    assert (table["var_px"] >= 0).all() and (table["spread_px"] >= 0).all()
    first = table["step"] == 0  # b_0 is the initial belief: the true start, no spread
    assert abs(table["spread_px"][first]).max() < 1e-6
    assert abs(table["residual_action_v"] + table["predicted_action_v"]).max() <= 1.0 + 1e-6  # = the recorded action
