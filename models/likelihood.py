"""The inverse's likelihood: the agent's latent observations, its beliefs and its actions (DESIGN §5).

Complete-data log-likelihood of one trial given its observation sequence o_{1:T}:

    Σ_t [ ln O(o_t | s_t; θ) + ln π(a_t | b_t; θ) ],   b_t = EKF(b_{t-1}, a_{t-1}, o_t; θ),

with π a Gaussian of std σ_a around the actor's output, censored at the ±1 joystick bounds.
Sums are per trial over its rows; averages over particles. Everything is batched over
trials × particles, with a loop over time only.

    action_log_prob(a, mean, σ_a)                      ->  (...)
    complete_log_likelihood(model, trials, θ, σ_a, o)  ->  (N, L)
    standardised_noise(model, trials, θ, o)            ->  ε = (o − (v, w)) / σ_obs(θ), the same shape
    prefix_tree(trials, o)                             ->  the draws' distinct prefixes, reusable
    backward_in_chunks(model, draw_chunks(trials, o), θ(), σ_a(), w)  ->  the same summed, gradients accumulated
    particle_filter(model, trials, θ, σ_a, L, gen)     ->  log p(a | s; θ) (N,), posterior draws of o
    boosted_particle_filter(..., boost)                ->  the same, with boost × L on the trials it loses
    sharded_particle_filter(..., boost)                ->  the same on shards of the trials, over threads
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

from models import belief as B
from models import parallel
from models.features import belief_part
from models.networks import Actor
from models.task import TaskSpec
from models.trials import Trials

SATURATION = 1.0 - 1e-4  # |a| at or beyond this counts as a saturated (censored) joystick
LOG_2PI = math.log(2 * math.pi)


class PolicyModel(NamedTuple):
    spec: TaskSpec
    actor: Actor
    dt: float


def action_log_prob(action: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """ln π(a | mean, σ) per component summed over the 2 action components, (…, 2) → (…).

    Interior values: Gaussian density. Values at a bound: the probability mass the Gaussian puts
    beyond it (the recorded joystick saturates), so clipped data do not look impossible.
    """
    z = (action - mean) / sigma
    density = -0.5 * z * z - torch.log(sigma) - 0.5 * LOG_2PI
    upper = torch.special.log_ndtr((mean - 1.0) / sigma)  # P(a* ≥ 1)
    lower = torch.special.log_ndtr((-1.0 - mean) / sigma)  # P(a* ≤ -1)
    out = torch.where(action >= SATURATION, upper, torch.where(action <= -SATURATION, lower, density))
    return out.sum(-1)


def _obs_std(params: B.AgentParams) -> torch.Tensor:
    return torch.stack((params.obs_noise_v, params.obs_noise_w), -1)


def _obs_std_per_trial(model: PolicyModel, theta: torch.Tensor, n: int) -> torch.Tensor:
    """σ_obs for θ (D,) or (N, D), shaped (N or 1, 1, 1, 2) against draws (N, L, T+1, 2)."""
    return _obs_std(B.AgentParams.from_theta(model.spec, _per_trial(theta, n, 1))).unsqueeze(2)


def _obs_log_prob(obs: torch.Tensor, state: torch.Tensor, params: B.AgentParams) -> torch.Tensor:
    std = _obs_std(params)
    z = (obs - state[..., B.V:B.W + 1]) / std
    return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)


def _per_trial(x: torch.Tensor, n: int, trailing: int) -> torch.Tensor:
    """θ (D,) or (N, D) → (N or 1, 1, D); σ_a () or (N,) → (N or 1, 1, 1): broadcastable over
    (trials, particles) and sliceable by the running trials."""
    x = x.reshape(-1, *x.shape[x.dim() - trailing:]) if trailing else x.reshape(-1)
    if x.shape[0] not in (1, n):
        raise ValueError(f"expected 1 or {n} rows, got {x.shape[0]}")
    return x.unsqueeze(1) if trailing else x.view(-1, 1, 1)


def _by_length(trials: Trials) -> tuple[torch.Tensor, list[int]]:
    """Order putting the longest trials first, and how many trials are still running at each row.

    Trials are contiguous (present rows, then padding), so after sorting the running ones at row t
    are the first n_t: the batch shrinks with time instead of computing padding."""
    lengths = trials.lengths
    order = torch.argsort(lengths, descending=True, stable=True)
    T1 = trials.mask.shape[1]
    running = (lengths.unsqueeze(1) > torch.arange(T1, device=lengths.device)).sum(0).tolist()
    return order, running


def _sorted_parameters(model: PolicyModel, theta: torch.Tensor, sigma_a: torch.Tensor, order: torch.Tensor):
    """σ_a in the trials' running order, shaped (N or 1, 1, 1); the filter's parameters and θ in the
    unit box (the actor's input), each (N or 1, 1, ·) in the same order."""
    n = len(order)
    theta = _per_trial(theta, n, 1)
    sigma = _per_trial(sigma_a, n, 0)
    if theta.shape[0] == n:
        theta = theta[order]
    if sigma.shape[0] == n:
        sigma = sigma[order]
    params = B.AgentParams.from_theta(model.spec, theta)  # each (N or 1, 1)
    return sigma, params, model.spec.theta_to_unit(theta)


def _policy_log_prob(model: PolicyModel, belief: B.PoseBelief, t: int, theta_unit: torch.Tensor,
                     action: torch.Tensor, sigma: torch.Tensor, grouped: bool = False) -> torch.Tensor:
    """ln π(a_t | b_t; θ) for a belief batch (…); theta_unit (θ through the prior box) broadcastable.
    grouped: the batch is (m, L) with each trial's L particles close together (see _policy_mean)."""
    return action_log_prob(action, _policy_mean(model, belief, t, theta_unit, grouped), sigma)


# Particles per trial from which the filter's weights take Actor.forward_grouped (a trial's
# particles at one step as a group). Its per-group work pays off only over enough rows: on the
# filter's weight rows of a simulated agent (500 trials, one thread, an AMD Zen 3) it took 0.49 ×
# forward_split's time at 128 particles, 0.81 × at 64, 1.4 × at 32 and 2.3 × at 16. The whole
# filter of 500 trials × 128 particles (boosted): 4.38–4.45 s against 4.92–5.35 s (min and median
# of 4, interleaved), its log-marginal 13285 ± 14 against 13286 ± 12 (mean ± sd over the 4 seeds).
GROUPED_PARTICLES = 64


def _policy_mean(model: PolicyModel, belief: B.PoseBelief, t: int, theta_unit: torch.Tensor,
                 grouped: bool = False) -> torch.Tensor:
    part = belief_part(belief, t, model.spec)
    if grouped and part.dim() == 3 and part.shape[1] >= GROUPED_PARTICLES:
        return model.actor.forward_grouped(part, theta_unit)
    return model.actor.forward_split(part, theta_unit)


def _initial(states: torch.Tensor, spec: TaskSpec) -> B.PoseBelief:
    """b_0 for each trial (states (N, T+1, 5)), one particle wide (N, 1): the same for every particle."""
    return B.PoseBelief.from_belief(B.initial_belief(states[:, 0].unsqueeze(1), spec))


def _slice(belief: B.PoseBelief, n: int) -> B.PoseBelief:
    return B.PoseBelief(belief.mean[:n], belief.pose[:n], belief.vel[:n])


def _distinct_prefixes(node: torch.Tensor, value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct (parent node, o_t) pairs: node (m, L) each draw's node at t−1, value (m, L, 2) its o_t.

    Returns (first (R,): the flat index of one draw per distinct pair, inverse (m, L): each draw's
    new node in 0..R−1). Exact comparison is right: copies made by resampling are bitwise equal."""
    m, L = node.shape
    # Refine the group id one component at a time with 1-D uniques (torch.unique over rows is
    # slow): id · K + (the component's rank among its K distinct values) is exact in int64.
    inverse = node.reshape(-1)
    for component in value.detach().reshape(m * L, -1).unbind(-1):
        values, rank = torch.unique(component, return_inverse=True)
        _, inverse = torch.unique(inverse * len(values) + rank, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), m * L, dtype=torch.long, device=node.device)
    first = first.scatter_reduce(0, inverse, torch.arange(m * L, device=node.device), "amin")
    return first, inverse.view(m, L)


def _rows(x, index: torch.Tensor):
    """Per-trial values (N or 1, ...) for the rows whose trials are `index` (shared ones as they are)."""
    return x if x.shape[0] == 1 else x[index]


class PrefixTree(NamedTuple):
    """The draws' distinct prefixes o_{1:t} as a tree (see complete_log_likelihood), in the trials'
    running order. It depends on the draws alone, so an M-step's Adam steps, which all run on the
    same draws, build it once."""

    order: torch.Tensor  # (N,) the trials, longest first
    running: list[int]  # how many trials are still running at each row
    # per row t ≥ 1 (None where no trial runs): first (R,) one draw per node, parent (R,) each node's
    # parent among the nodes at t − 1, trial (R,) each node's trial, node (n_t, L) each draw's node
    rows: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None]


def prefix_tree(trials: Trials, obs: torch.Tensor) -> PrefixTree:
    """The tree of obs (N, L, T+1, 2): one node per distinct (parent, o_t) at each row."""
    n, L = obs.shape[:2]
    order, running = _by_length(trials)
    obs = obs[order]
    node = torch.arange(n, device=obs.device).unsqueeze(1).expand(n, L)  # each draw's node at t
    rows: list = []
    for t, n_t in enumerate(running[1:], start=1):
        if n_t == 0:
            rows.append(None)
            continue
        first, new_node = _distinct_prefixes(node[:n_t], obs[:n_t, :, t])
        rows.append((first, node[:n_t].reshape(-1)[first], first // L, new_node))
        node = new_node
    return PrefixTree(order, running, rows)


class _PendingRow(NamedTuple):
    """A row t of complete_log_likelihood whose nodes' beliefs wait for the actor."""
    t: int
    running: int  # trials still running at t
    trial: torch.Tensor  # (R,) each node's trial
    node: torch.Tensor  # (running, L) each draw's node
    belief: B.PoseBelief  # (R, 1, ·)
    o_t: torch.Tensor  # (R, 1, 2)
    state: torch.Tensor  # (R, 1, 5)
    params: B.AgentParams  # each (R or 1, 1)


def complete_log_likelihood(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor,
                            obs: torch.Tensor, per_step: bool = False, noise: bool = False,
                            tree: PrefixTree | None = None) -> torch.Tensor:
    """Σ_t ln O(o_t|s_t;θ) + ln π(a_t|b_t;θ) per trial and observation sequence.

    obs (N, L, T+1, 2): obs[:, :, t] is o_t (index 0 unused: b_0 comes from the initial state).
    theta (D,) or (N, D); sigma_a () or (N,). Returns (N, L), or (N, L, T+1) per row with per_step
    (zero on padding rows).

    noise: obs holds the standardised observation noise ε_t (see standardised_noise) and
    o_t = (v_t, w_t) + σ_obs(θ) ε_t moves with θ; the returned sum is Σ_t ln π(a_t|b_t;θ), the
    complete-data log-likelihood of (ε, a) up to ln N(ε; 0, I), which does not depend on θ. Its
    θ-gradient has the same posterior mean (the marginal score) with far less Monte Carlo noise in
    the observation-noise directions, where ∇ ln O(o|s;θ) of fixed draws is large and random.

    Each distinct prefix o_{1:t} is evaluated once. A particle filter's posterior draws share their
    early history (every resampling copies particles, and ancestor tracing follows the copies):
    on simulated agents (500 trials, 32 or 128 particles) only 27–31 % of the trial × particle ×
    row beliefs were distinct. So the draws become a tree (prefix_tree; pass `tree` to reuse one
    built for these trials and draws), one node per distinct (parent, o_t), with rows = all running
    trials' nodes at t; results are gathered back per draw.
    """
    n, L = obs.shape[:2]
    tree = prefix_tree(trials, obs) if tree is None else tree
    order = tree.order
    states, actions, obs = trials.states[order], trials.actions[order], obs[order]
    sigma, params, theta_unit = _sorted_parameters(model, theta, sigma_a, order)
    belief = _initial(states, model.spec)  # one node per trial: (N, 1, ·)
    terms: list[torch.Tensor | None] = [
        _policy_log_prob(model, belief, 0, theta_unit, actions[:, 0].unsqueeze(1), sigma).expand(n, L)]
    pending: list[_PendingRow] = []

    def flush() -> None:
        """The pending rows' action terms in one actor pass (the belief recursion is sequential in t,
        the actor is not: one pass over many rows instead of one per row)."""
        if not pending:
            return
        steps = torch.cat([torch.full((len(r.trial), 1), r.t, dtype=torch.long, device=obs.device) for r in pending])
        trial = torch.cat([r.trial for r in pending])
        beliefs = B.PoseBelief(*(torch.cat(parts) for parts in zip(*(r.belief for r in pending))))
        term = _policy_log_prob(model, beliefs, steps, _rows(theta_unit, trial),
                                actions[trial, steps[:, 0]].unsqueeze(1), _rows(sigma, trial))  # (R, 1)
        for r, row_term in zip(pending, term.split([len(r.trial) for r in pending])):
            if not noise:
                row_term = row_term + _obs_log_prob(r.o_t, r.state, r.params)
            terms[r.t] = torch.nn.functional.pad(row_term[:, 0][r.node], (0, 0, 0, n - r.running))  # (N, L)
        pending.clear()

    for t, (n_t, row) in enumerate(zip(tree.running[1:], tree.rows), start=1):
        if row is None:
            terms.append(torch.zeros((n, L), dtype=obs.dtype, device=obs.device))
            continue
        terms.append(None)  # flush fills it in
        first, parent, trial, node = row
        p_t = B.AgentParams(*(_rows(x, trial) for x in params))  # each (R or 1, 1)
        o_t = obs[:n_t, :, t].reshape(-1, 1, 2)[first]  # (R, 1, 2)
        state = states[trial, t].unsqueeze(1)  # (R, 1, 5)
        if noise:
            o_t = state[..., B.V:B.W + 1] + _obs_std(p_t) * o_t
        belief = B.predict_update_pose(B.PoseBelief(*(x[parent] for x in belief)),
                                       actions[trial, t - 1].unsqueeze(1), o_t, p_t, model.dt)
        pending.append(_PendingRow(t, n_t, trial, node, belief, o_t, state, p_t))
        if sum(len(r.trial) for r in pending) >= ACTOR_ROWS:
            flush()
    flush()
    out = torch.stack(terms, -1)
    if not per_step:
        out = out.sum(-1)
    return out[torch.argsort(order)]


# Nodes per actor pass of complete_log_likelihood: the activations (rows × 256 hidden units, kept
# for the backward pass) stay bounded whatever the trials' length and the draws' sharing. Against
# one pass per row, a gradient step on the filter's draws of 150 simulated trials × 16 particles
# (an M-step's) took 0.094–0.096 s instead of 0.137–0.163 s on one thread. Small enough that two
# threads' activations (scores in pairs, an M-step's chunks) stay in a shared 32 MB L3 cache: on a
# 2-core AMD EPYC, scores on two filters' draws (500 trials × 128 particles) took 4.2–4.7 s side by
# side with 2048 nodes a pass against 6.5–8.6 s with 32 768, and 10 Adam steps on 150 × 16
# 1.6–1.8 s alone and 1.9–2.5 s two at once against 2.0–2.6 s and 2.6–2.9 s.
ACTOR_ROWS = 2048

# Trials × particles per chunk of the M-steps' and the scores' gradients: one chunk's autograd graph
# per thread at a time (see backward_in_chunks); the actor's passes within a chunk are ACTOR_ROWS.
CHUNK_ROWS = 8192


def trial_chunks(trials: Trials, obs: torch.Tensor, order: torch.Tensor | None = None,
                 chunk_rows: int = CHUNK_ROWS):
    """(trial indices, those trials without padding columns, their draws) in chunks of about
    chunk_rows trials × particles, taking the trials in `order` (default: as given)."""
    order = torch.arange(trials.n) if order is None else order
    for idx in torch.split(order, max(1, chunk_rows // obs.shape[1])):
        sub = trials.subset(idx).trimmed()
        yield idx, sub, obs[idx, :, :sub.mask.shape[1]]


class DrawChunk(NamedTuple):
    trials: Trials  # a chunk of the trials, without padding columns
    obs: torch.Tensor  # their draws (n, L, T+1, 2)
    tree: PrefixTree  # the draws' prefix tree
    index: torch.Tensor  # (n,) long: the chunk's trials among all of them


def draw_chunks(trials: Trials, obs: torch.Tensor, chunk_rows: int = CHUNK_ROWS) -> list[DrawChunk]:
    """The trials and their draws obs in chunks of about chunk_rows trials × particles, trials of
    similar length together (so the shrinking batch still pays off), each with its prefix tree:
    what backward_in_chunks runs on, built once for all of an M-step's gradient evaluations."""
    order = torch.argsort(trials.lengths, descending=True, stable=True)
    return parallel.map(lambda c: DrawChunk(c[1], c[2], prefix_tree(c[1], c[2]), c[0]),
                        trial_chunks(trials, obs, order, chunk_rows))


def backward_in_chunks(model: PolicyModel, chunks: list[DrawChunk], theta_fn: Callable[[], torch.Tensor],
                       sigma_fn: Callable[[], torch.Tensor], scale: float, noise: bool = False) -> float:
    """Backpropagate scale · Σ_n mean_l complete_log_likelihood chunk by chunk over trials
    (chunks from draw_chunks).

    The parameters behind theta_fn (θ (D,), or (N, D) a row per trial) and sigma_fn (σ_a (), or
    (N,)) accumulate .grad as if the whole sum had been differentiated at once, but peak memory is
    one chunk's graph per thread: each chunk's gradient with respect to θ and σ_a (over
    parallel.map's threads), summed in the chunks' order, then one backward through theta_fn and
    sigma_fn. Rows per trial let one pass serve several fits at once (see inverse._em_runs).
    Returns the (unscaled) sum. noise: the draws are standardised noise (see complete_log_likelihood).
    """
    theta, sigma = theta_fn(), sigma_fn()
    n = sum(len(c.index) for c in chunks)
    per_trial = [x.dim() == d and x.shape[0] == n for x, d in ((theta, 2), (sigma, 1))]

    def rows(x: torch.Tensor, own: bool, chunk: DrawChunk) -> torch.Tensor:
        return (x.detach()[chunk.index] if own else x.detach()).requires_grad_(True)

    def chunk_gradient(chunk: DrawChunk) -> tuple[float, torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            th, sg = rows(theta, per_trial[0], chunk), rows(sigma, per_trial[1], chunk)
            q = complete_log_likelihood(model, chunk.trials, th, sg, chunk.obs, noise=noise, tree=chunk.tree).mean(1).sum()
            g_theta, g_sigma = torch.autograd.grad(q, (th, sg))
        return float(q.detach()), g_theta, g_sigma

    parts = parallel.map(chunk_gradient, chunks)
    if not parts:
        return 0.0

    def summed(i: int, x: torch.Tensor, own: bool) -> torch.Tensor:
        if not own:
            return scale * torch.stack([p[i] for p in parts]).sum(0)
        g = torch.zeros_like(x)
        for chunk, p in zip(chunks, parts):
            g[chunk.index] = p[i]  # each trial is in one chunk
        return scale * g

    ends = [(x, summed(i, x, own)) for i, x, own in ((1, theta, per_trial[0]), (2, sigma, per_trial[1]))
            if x.requires_grad]
    if ends:
        torch.autograd.backward(*zip(*ends))
    return sum(p[0] for p in parts)


class ParticleResult(NamedTuple):
    log_marginal: torch.Tensor  # (N,) estimate of ln p(a_{0:T} | s_{0:T}; θ) per trial
    obs: torch.Tensor  # (N, L, T+1, 2) draws from p(o_{1:T} | s, a; θ) by ancestor tracing
    ess: torch.Tensor  # (N, T+1) effective sample size before each resampling
    particles: torch.Tensor  # (N,) long: the particles each trial's filter ran with


def systematic_resample(log_w: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Ancestor indices (N, L) from log weights (N, L): one uniform per trial, L evenly spaced points."""
    n, L = log_w.shape
    w = torch.softmax(log_w, -1)
    cdf = torch.cumsum(w, -1)
    cdf[:, -1] = 1.0
    u = (torch.rand((n, 1), generator=generator, dtype=w.dtype, device=w.device)
         + torch.arange(L, dtype=w.dtype, device=w.device)) / L
    return torch.searchsorted(cdf, u).clamp_max(L - 1)


def _linearised_proposal(model: PolicyModel, belief: B.PoseBelief, parents: torch.Tensor, prev_action: torch.Tensor,
                         t: int, theta_unit: torch.Tensor, params: B.AgentParams, obs_mean: torch.Tensor,
                         obs_std: torch.Tensor, action: torch.Tensor, sigma: torch.Tensor,
                         prior_model: PolicyModel | None = None):
    """Gaussian approximation of p(o_t | s_t, a_t, b_{t-1}) ∝ O(o_t | s_t) π(a_t | b_t(o_t)).

    The actor's output is linearised in o_t around the prior mean o*: μ(o) ≈ μ* + J (o − o*), μ* per
    particle, J per trial at the particles' mean belief (forward-mode derivatives along the two
    observation axes in one vectorised pass). Against a J per particle: the same effective sample
    size and log-marginal noise on 100 simulated trials, and the filter at N=500, T=15, L=50 in
    2.9 s instead of 7.8 s. With o ~ N(o*, R) and a ~ N(μ(o), σ²I) the posterior is Gaussian:
    Σ = (R⁻¹ + JᵀJ/σ²)⁻¹, m = o* + Σ Jᵀ (a − μ*)/σ². Returns (mean (m, L, 2), Cholesky factor of Σ
    (m, 1, 2, 2), one per trial).

    parents (m, L): the resampled ancestor of each particle (sorted per trial, as systematic_resample
    returns them). Copies of one ancestor hold the same belief, so μ* is computed once per distinct
    ancestor: on simulated agents 76–83 % of the particles, and one per trial at t = 1. prior_model:
    the model μ* is taken from (default: model; see _proposal_model), J is always the actor's.
    """
    mu = _distinct_prior_action(prior_model or model, belief, parents, prev_action, t, theta_unit, params,
                                obs_mean[:, :1])
    # One Jacobian per trial, at the particles' mean belief: m rows instead of m × L (the slope
    # varies little across a trial's particles; the weights stay exact anyway).
    centre = B.PoseBelief(*(x.mean(1, keepdim=True).expand(-1, 3, -1) for x in belief))  # (m, 3, ·)
    J = _observation_jacobian(
        lambda o: _policy_mean(model, B.predict_update_pose(centre, prev_action, o, params, model.dt), t, theta_unit),
        obs_mean[:, :1])
    prec = torch.diag_embed(obs_std ** -2).expand_as(J) + J.transpose(-1, -2) @ J / sigma.unsqueeze(-1) ** 2
    cov = torch.linalg.inv(prec)
    resid = (action - mu).unsqueeze(-1)
    mean = obs_mean + (cov @ J.transpose(-1, -2) @ resid).squeeze(-1) / sigma ** 2
    return mean, torch.linalg.cholesky(B.symmetrise(cov))


def _distinct_prior_action(model: PolicyModel, belief: B.PoseBelief, parents: torch.Tensor, prev_action: torch.Tensor,
                           t: int, theta_unit: torch.Tensor, params: B.AgentParams, obs: torch.Tensor) -> torch.Tensor:
    """μ* (m, L, 2): the actor at b_t(o) from each particle's belief (m, L, ·), one row per distinct
    parent (parents (m, L), sorted per trial); obs (m, 1, 2) and the per-trial inputs as the filter's."""
    m, L = parents.shape
    new = torch.ones_like(parents, dtype=torch.bool)
    new[:, 1:] = parents[:, 1:] != parents[:, :-1]
    trial, particle = torch.nonzero(new, as_tuple=True)  # (R,) each: one particle per distinct parent
    position = (torch.cumsum(new.reshape(-1), 0) - 1).view(m, L)  # each particle's distinct row
    distinct = B.PoseBelief(*(x[trial, particle].unsqueeze(1) for x in belief))  # (R, 1, ·)
    rows = B.AgentParams(*(_rows(x, trial) for x in params))
    b_t = B.predict_update_pose(distinct, prev_action[trial], obs[trial], rows, model.dt)
    mu = _policy_mean(model, b_t, t, _rows(theta_unit, trial))  # (R, 1, 2)
    return mu[:, 0][position]


# Rank of the actor's hidden layers in the proposal's μ* (see _proposal_model); 0: the actor itself.
# On 500 trials simulated at three agents' θ (benchmarks.recovery, seed 7), 128 particles, one
# thread: the filter 13–19 % faster with the same effective sample size (100.4, 107.4–107.5 and
# 104.2–104.3 mean) and log-marginal (means of 4 filters within their spread). Two 256-particle
# boosted filters at two fits' θ̂: 17.1 s against 21.2 s and 9.8 s against 11.4 s, log-marginal
# 12415 ± 18 against 12386 ± 37 and 13301 ± 4 against 13300 ± 5 (mean ± sd over 6).
PROPOSAL_RANK = 32
# Below this many rows along the recorded trajectories, the proposal keeps the actor itself (its
# μ* pass is cheap there, and too few rows leave the projection's directions underdetermined).
PROPOSAL_MIN_ROWS = 512


def _proposal_model(model: PolicyModel, states: torch.Tensor, actions: torch.Tensor, running: list[int],
                    params: B.AgentParams, theta_unit: torch.Tensor) -> PolicyModel:
    """The model with the actor projected (Actor.projected) on the beliefs along each trial with o_t
    the recorded velocities: the prior-mean observation the proposal's μ* is taken at, from every
    particle's belief, which spreads around this one. For μ* only: the proposal may be anything
    (the weights stay exact), and μ* is about half of the filter's actor passes (one per distinct
    parent; the weights' pass is one per particle). states, actions, params and theta_unit in the
    trials' running order (see particle_filter)."""
    rows = sum(running[1:])
    if PROPOSAL_RANK <= 0 or rows < PROPOSAL_MIN_ROWS:
        return model
    belief = _initial(states, model.spec)
    parts, thetas = [], []
    for t, m in enumerate(running[1:], start=1):
        if m == 0:
            break
        p_t = B.AgentParams(*(x[:m] for x in params))
        belief = B.predict_update_pose(_slice(belief, m), actions[:m, t - 1].unsqueeze(1),
                                       states[:m, t, B.V:B.W + 1].unsqueeze(1), p_t, model.dt)
        parts.append(belief_part(belief, t, model.spec)[:, 0])
        thetas.append(theta_unit[:m, 0] if theta_unit.shape[0] > 1 else theta_unit[0])
    theta_rows = torch.cat(thetas) if theta_unit.shape[0] > 1 else theta_unit[0]
    return model._replace(actor=model.actor.projected(torch.cat(parts), theta_rows, PROPOSAL_RANK))


# Forward-difference step of _observation_jacobian, in the observations' units (m/s, rad/s).
JACOBIAN_STEP = 1e-3


def _observation_jacobian(act: Callable[[torch.Tensor], torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """∂act/∂o at obs (m, 1, 2) by forward differences: (m, 1, 2 action, 2 obs). act maps o (m, 3, 2)
    to actions (m, 3, 2) row by row, the belief it starts from held three times along dim 1: at o,
    and o moved by JACOBIAN_STEP along each axis, in one pass without gradients.

    J only shapes the proposal (the weights are exact whatever it is). Against one reverse pass
    through both rows (autograd's graph and backward over some 300 small ops a row): a filter of 150
    simulated trials at 16 particles (EM's E-step) took 0.56 s against 0.80 s, with the same
    effective sample size (13.63 of 16, mean over 3 filters); at 500 trials and 128 particles,
    where the rows are large, no faster or slower (5.8 s against 5.6 s)."""
    step = JACOBIAN_STEP * torch.eye(2, dtype=obs.dtype, device=obs.device)  # (2 axis, 2)
    out = act(torch.cat((obs, obs + step), 1))  # (m, 3, 2 action)
    return ((out[:, 1:] - out[:, :1]).transpose(1, 2) / JACOBIAN_STEP).unsqueeze(1)


def _gaussian_log_prob_chol(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    z = torch.linalg.solve_triangular(chol, (x - mean).unsqueeze(-1), upper=False).squeeze(-1)
    return -0.5 * (z * z).sum(-1) - torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1) - LOG_2PI


@torch.no_grad()
def particle_filter(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor, L: int,
                    generator: torch.Generator | None = None, proposal: str = "linearised") -> ParticleResult:
    """Particle filter over the agent's observations, weighted by its action likelihood.

    proposal "linearised" (default): o_t from a Gaussian fitted to O(o_t | s_t) π(a_t | b_t(o_t))
    with the actor linearised in o_t, importance-weighted exactly. "prior": the bootstrap filter,
    o_t ~ O(o_t | s_t; θ) (the recorded s_t gives the true velocities) weighted by π(a_t | b_t).
    Systematic resampling at every row; the L final particles' ancestral lines are the posterior
    draws. The product of mean weights estimates the marginal likelihood. theta (D,) or (N, D),
    sigma_a () or (N,). Trials run longest first, so finished ones drop out of the batch.
    """
    if proposal not in ("linearised", "prior"):
        raise ValueError(f"unknown proposal {proposal!r}")
    n, T1 = trials.mask.shape
    dtype, device = trials.states.dtype, trials.states.device
    order, running = _by_length(trials)
    states, actions = trials.states[order], trials.actions[order]
    sigma, params, theta_unit = _sorted_parameters(model, theta, sigma_a, order)
    obs_std_all = _obs_std(params)  # (N or 1, 1, 2)
    log_marginal = torch.zeros(n, dtype=dtype, device=device)
    obs_hist = torch.zeros((T1, n, L, 2), dtype=dtype, device=device)
    ancestors = torch.arange(L, device=device).expand(T1, n, L).clone()
    ess = torch.full((n, T1), float(L), dtype=dtype, device=device)
    log_L = math.log(L)
    # b_0 is the same for every particle: its action term is one number per trial, no resampling.
    belief = _initial(states, model.spec)
    log_marginal += _policy_log_prob(model, belief, 0, theta_unit, actions[:, 0].unsqueeze(1), sigma)[:, 0]
    belief = B.PoseBelief(*(x.expand(n, L, x.shape[-1]) for x in belief))
    parents = torch.zeros((n, L), dtype=torch.long, device=device)  # each particle's resampled ancestor
    prior_model = (_proposal_model(model, states, actions, running, params, theta_unit)
                   if proposal == "linearised" else model)
    for t in range(1, T1):
        m = running[t]
        if m == 0:
            break
        th, sg = theta_unit[:m], sigma[:m]
        p_t = B.AgentParams(*(x[:m] for x in params))
        obs_std = obs_std_all[:m]
        belief = _slice(belief, m)
        action = actions[:m, t].unsqueeze(1).expand(m, L, 2)
        prev_action = actions[:m, t - 1].unsqueeze(1)
        obs_mean = states[:m, t, B.V:B.W + 1].unsqueeze(1).expand(m, L, 2).contiguous()
        noise = torch.randn((m, L, 2), generator=generator, dtype=dtype, device=device)
        if proposal == "prior":
            obs = obs_mean + obs_std * noise
            log_correction = 0.0
        else:
            q_mean, q_chol = _linearised_proposal(model, belief, parents[:m], prev_action, t, th, p_t, obs_mean,
                                                  obs_std, action, sg, prior_model)
            obs = q_mean + (q_chol @ noise.unsqueeze(-1)).squeeze(-1)
            z = (obs - obs_mean) / obs_std
            log_prior = (-0.5 * z * z - torch.log(obs_std) - 0.5 * LOG_2PI).sum(-1)
            log_correction = log_prior - _gaussian_log_prob_chol(obs, q_mean, q_chol)
        obs_hist[t, :m] = obs
        belief = B.predict_update_pose(belief, prev_action, obs, p_t, model.dt)
        log_w = _policy_log_prob(model, belief, t, th, action, sg, grouped=True) + log_correction
        log_marginal[:m] += torch.logsumexp(log_w, -1) - log_L
        w = torch.softmax(log_w, -1)
        ess[:m, t] = 1.0 / (w * w).sum(-1)
        idx = systematic_resample(log_w, generator)
        ancestors[t, :m] = idx
        parents = idx
        belief = B.PoseBelief(*(torch.gather(x, 1, idx.unsqueeze(-1).expand(m, L, x.shape[-1])) for x in belief))
    # Ancestor tracing: the final particle k descends from pre-resampling particle ancestors[T][k]
    # at T, whose parent at T-1 is ancestors[T-1][that], and so on (identity past a trial's end).
    draws = torch.zeros((n, L, T1, 2), dtype=dtype, device=device)
    k = torch.arange(L, device=device).expand(n, L)
    for t in range(T1 - 1, 0, -1):
        k = torch.gather(ancestors[t], 1, k)
        draws[:, :, t] = torch.gather(obs_hist[t], 1, k.unsqueeze(-1).expand(n, L, 2))
    inverse = torch.argsort(order)
    return ParticleResult(log_marginal[inverse], draws[inverse], ess[inverse],
                          torch.full((n,), L, dtype=torch.long, device=device))


def boosted_particle_filter(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor, L: int,
                            generator: torch.Generator | None = None, proposal: str = "linearised",
                            boost: int = 1, below: float = 13.0) -> ParticleResult:
    """particle_filter with L particles, run again with boost × L on the trials where some row's
    effective sample size fell below `below` particles; their draws are L of the larger filter's
    lines.

    The filter loses trials where the agent decelerates or stops: its action is a steep function of
    the believed distance there, the few particle histories that explain it carry all the weight
    (ESS of 1–5 particles out of 64 or 1024), and such a trial's log-marginal estimate falls far
    short (on a simulated agent with 500 trials, one trial was 84 below at 64 particles against
    1024; ten trials held 53–75 % of the whole shortfall). Their draws then bias the score. The
    floor is a number of particles, not a share: a trial's Monte Carlo error goes with its worst
    rows' effective sample size, whatever L. The second filter is independent of the first, so
    choosing the trials by the first biases nothing.
    The draws kept are every boost-th final line from a random offset: after the last systematic
    resampling that is systematic resampling with L points (the shapes stay (N, L, ·)).
    (Sending the trials an earlier filter at a nearby θ lost straight to boost × L does not pay:
    being lost is not persistent enough. At three simulated agents' true θ (500 trials, 128
    particles), another independent filter lost 63–71 % of the trials one filter lost, and a carried
    trial costs boost first passes against 1 + boost · p.)"""
    pf = particle_filter(model, trials, theta, sigma_a, L, generator, proposal)
    if boost <= 1:
        return pf
    min_ess = pf.ess.masked_fill(~trials.mask, math.inf).amin(1)
    hard = torch.nonzero(min_ess < below).squeeze(1)
    if len(hard) == 0:
        return pf
    sub = trials.subset(hard).trimmed()
    theta_rows, sigma_rows = _trial_parameters(theta, sigma_a, hard, trials.n)
    again = particle_filter(model, sub, theta_rows, sigma_rows, boost * L, generator, proposal)
    offset = torch.randint(boost, (len(hard), 1), generator=generator, device=hard.device)
    lines = offset + boost * torch.arange(L, device=hard.device)  # (H, L)
    T1 = sub.mask.shape[1]  # the lost trials' longest: their draws past it are zero already
    obs, ess, particles = pf.obs.clone(), pf.ess.clone(), pf.particles.clone()
    obs[hard, :, :T1] = torch.gather(again.obs, 1, lines[:, :, None, None].expand(-1, -1, T1, 2))
    ess[hard] = float(boost * L)
    ess[hard, :T1] = again.ess
    particles[hard] = boost * L
    log_marginal = pf.log_marginal.clone()
    log_marginal[hard] = again.log_marginal
    return ParticleResult(log_marginal, obs, ess, particles)


def _trial_parameters(theta: torch.Tensor, sigma_a: torch.Tensor, idx: torch.Tensor, n: int):
    """θ (D,) or (N, D) and σ_a () or (N,) for the trials idx of n (shared ones as they are)."""
    return (theta[idx] if theta.dim() == 2 and theta.shape[0] == n else theta,
            sigma_a[idx] if sigma_a.dim() == 1 and sigma_a.shape[0] == n else sigma_a)


# Trials per shard of sharded_particle_filter: 4 shards of 500 trials, enough to keep two threads
# busy while trials of every length go to each (one shard below 250 trials).
SHARD_TRIALS = 125


def sharded_particle_filter(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor, L: int,
                            generator: torch.Generator | None = None, proposal: str = "linearised",
                            boost: int = 1, below: float = 13.0, shard_trials: int | None = None) -> ParticleResult:
    """boosted_particle_filter (boost 1: particle_filter) on n // shard_trials shards of the trials,
    over parallel.map's threads; the same ParticleResult, in the trials' order.

    The trials' filters are independent of each other, so shards change nothing but the random
    numbers: shard k takes every k-th trial by length (each gets trials of every length, so they
    take about as long) and its own generator, seeded from `generator`. The shards depend on the
    trials alone, so the result does not depend on the number of threads. With one shard the
    filter runs on `generator` itself. shard_trials None: SHARD_TRIALS."""
    n = trials.n
    shards = n // (shard_trials or SHARD_TRIALS)
    if shards <= 1:
        return boosted_particle_filter(model, trials, theta, sigma_a, L, generator, proposal, boost, below)
    device = trials.states.device
    by_length = torch.argsort(trials.lengths, descending=True, stable=True)
    groups = [by_length[k::shards] for k in range(shards)]
    shard_gens = parallel.generators(generator, shards, device)

    def run(k: int) -> ParticleResult:
        theta_rows, sigma_rows = _trial_parameters(theta, sigma_a, groups[k], n)
        return boosted_particle_filter(model, trials.subset(groups[k]).trimmed(), theta_rows, sigma_rows, L,
                                       shard_gens[k], proposal, boost, below)

    results = parallel.map(run, range(shards))
    T1 = trials.mask.shape[1]
    log_marginal = torch.empty(n, dtype=trials.states.dtype, device=device)
    obs = torch.zeros((n, L, T1, 2), dtype=trials.states.dtype, device=device)
    ess = torch.empty((n, T1), dtype=trials.states.dtype, device=device)
    particles = torch.empty(n, dtype=torch.long, device=device)
    for idx, r in zip(groups, results):
        t1 = r.ess.shape[1]  # the shard's longest trial: past it, its rows are padding
        log_marginal[idx] = r.log_marginal
        obs[idx, :, :t1] = r.obs
        ess[idx] = r.particles.unsqueeze(1).to(ess.dtype)  # padding rows, as the filter leaves them
        ess[idx, :t1] = r.ess
        particles[idx] = r.particles
    return ParticleResult(log_marginal, obs, ess, particles)


def prior_observations(model: PolicyModel, trials: Trials, theta: torch.Tensor, L: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """o_t ~ O(o_t | s_t; θ) independently (the published estimator's samples): (N, L, T+1, 2)."""
    n, T1 = trials.mask.shape
    std = _obs_std_per_trial(model, theta, n)
    noise = torch.randn((n, L, T1, 2), generator=generator, dtype=trials.states.dtype, device=trials.states.device)
    return trials.states[:, :, B.V:B.W + 1].unsqueeze(1) + std * noise


def standardised_noise(model: PolicyModel, trials: Trials, theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """ε = (o − (v, w)) / σ_obs(θ) for draws obs (N, L, T+1, 2) made at θ (D,) or (N, D): the
    draws in the form complete_log_likelihood(..., noise=True) takes (zero on padding rows)."""
    std = _obs_std_per_trial(model, theta, trials.n)
    eps = (obs - trials.states[:, :, B.V:B.W + 1].unsqueeze(1)) / std
    return eps * trials.mask[:, None, :, None]
