"""What the inverse's tests share: the single network, its model, simulated trials, a quick fit's options."""

import copy
import math

import numpy as np
import torch

from models.agent.bundle import load_bundle
from models.data.trials import Trials, from_rollout
from models.inference import FitOptions
from models.inference.policy import PolicyModel, action_log_prob
from models.task import belief as B
from models.task.env import rollout, sample_starts
from models.task.features import belief_features

ENS = load_bundle("single")  # the one-network mechanics; the ensemble's have tests of their own
SPEC = ENS.spec
MODEL = PolicyModel(SPEC, ENS.actor, SPEC.world.dt)


def simulate(theta: dict, n: int, seed: int, action_noise: float = 0.05) -> Trials:
    gen = torch.Generator().manual_seed(seed)
    true = SPEC.theta_vector(theta)
    out = rollout(
        SPEC,
        ENS.policy(),
        true.expand(n, -1).clone(),
        sample_starts(SPEC, n, gen),
        gen,
        action_noise=action_noise,
        record=True,
    )
    return from_rollout(out.states, out.actions, out.steps, out.stopped)


def _two_row_case():
    """A two-row trial whose marginal p(a_0, a_1 | s; θ) = π(a_0|b_0) ∫ O(o_1|s_1) π(a_1|b_1(o_1)) do_1
    can be integrated by quadrature. Returns (model, trials, θ, σ_a, exact: θ, σ_a → ln p)."""
    d = torch.float64
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    theta = SPEC.theta_vector({"obs_noise_v": 0.4, "obs_noise_w": 0.3, "proc_noise_v": 0.5}, dtype=d)
    s0 = torch.tensor([-2.0, -0.5, 0.0, 0.0, 0.0], dtype=d)
    a0 = torch.tensor([0.9, 0.3], dtype=d)
    s1 = B.transition(s0, a0, torch.tensor(SPEC.world.gain_v, dtype=d), torch.tensor(SPEC.world.gain_w, dtype=d), 0.1)
    a1 = torch.tensor([0.8, 0.1], dtype=d)
    trials = Trials(
        torch.stack((s0, s1)).unsqueeze(0),
        torch.stack((a0, a1)).unsqueeze(0),
        torch.ones((1, 2), dtype=torch.bool),
        [1],
    )
    x, w = np.polynomial.hermite_e.hermegauss(80)  # Gauss–Hermite over o_1 = (v_1, w_1) + obs noise
    x, w = torch.tensor(x, dtype=d), torch.tensor(w / w.sum(), dtype=d)
    weights = (w.unsqueeze(1) * w.unsqueeze(0)).reshape(-1)

    grid = torch.stack(torch.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2)

    @torch.no_grad()
    def exact(theta, sigma, noise=None):
        """By quadrature; or, given standardised noise draws (M, 2), their plain Monte Carlo average."""
        params = B.AgentParams.from_theta(SPEC, theta)
        nodes, log_w = (
            (grid, weights.log())
            if noise is None
            else (noise, torch.full((len(noise),), -math.log(len(noise)), dtype=d))
        )
        obs = s1[3:5] + torch.stack((params.obs_noise_v, params.obs_noise_w), -1) * nodes
        b0 = B.initial_belief(s0, SPEC)
        b1 = B.update(
            B.predict(
                B.Belief(b0.mean.expand(len(obs), 5), b0.cov.expand(len(obs), 5, 5)),
                a0.expand(len(obs), 2),
                params,
                0.1,
            ),
            obs,
            params,
        )
        lp0 = action_log_prob(a0, model.actor(belief_features(b0, torch.tensor(0), theta, SPEC)), sigma)
        features = belief_features(b1, torch.ones(len(obs)), theta.expand(len(obs), -1), SPEC)
        lp1 = action_log_prob(a1.expand(len(obs), 2), model.actor(features), sigma)
        return float(lp0 + torch.logsumexp(lp1 + log_w, 0))

    return model, trials, theta, torch.tensor(0.08, dtype=d), exact


def _quick(**kw):
    """A small fit: the classical EM from one start unless told otherwise (scoring, where asked for,
    on 4 × EM's particles: the suite's budget, not the default's 8 ×)."""
    kw = {"optimizer": "adam", "starts": 1, "scoring_particles": 64, **kw}
    return FitOptions.of(particles=16, max_iterations=kw.pop("max_iterations", 8), m_steps=5, lr=0.08, **kw)
