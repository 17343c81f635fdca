"""The inverse's complete-data log-likelihood: the agent's latent observations, its beliefs and its
actions.

Complete-data log-likelihood of one trial given its observation sequence o_{1:T}:

    Σ_t [ ln O(o_t | s_t; θ) + ln π(a_t | b_t; θ) ],   b_t = EKF(b_{t-1}, a_{t-1}, o_t; θ),

with π the policy of models.inference.policy. Sums are per trial over its rows; averages over
particles. Everything is batched over trials × particles, with a loop over time only.

    complete_log_likelihood(model, trials, θ, σ_a, o)  ->  (N, L)
    standardised_noise(model, trials, θ, o)            ->  ε = (o − (v, w)) / σ_obs(θ), the same shape
    prefix_tree(trials, o)                             ->  the draws' distinct prefixes, reusable
    backward_in_chunks(model, draw_chunks(trials, o), θ(), σ_a(), w)  ->  the same summed, gradients accumulated

See docs/design/prefix-tree.md and docs/design/latent-noise.md.
"""

from __future__ import annotations

from typing import Callable, Iterator, NamedTuple, cast

import torch

from models.data.trials import Trials
from models.inference.policy import (
    PolicyModel,
    by_length,
    initial_pose,
    observation_log_prob,
    observation_std,
    observation_std_per_trial,
    policy_log_prob,
    rows_of,
    sigma_per_trial,
    sorted_parameters,
)
from models.runtime import parallel
from models.task import belief as B


def distinct_prefixes(node: torch.Tensor, value: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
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
    order, running = by_length(trials)
    obs = obs[order]
    node = torch.arange(n, device=obs.device).unsqueeze(1).expand(n, L)  # each draw's node at t
    rows: list = []
    for t, n_t in enumerate(running[1:], start=1):
        if n_t == 0:
            rows.append(None)
            continue
        first, new_node = distinct_prefixes(node[:n_t], obs[:n_t, :, t])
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


def complete_log_likelihood(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma_a: torch.Tensor,
    obs: torch.Tensor,
    per_step: bool = False,
    noise: bool = False,
    tree: PrefixTree | None = None,
) -> torch.Tensor:
    """Σ_t ln O(o_t|s_t;θ) + ln π(a_t|b_t;θ) per trial and observation sequence.

    obs (N, L, T+1, 2): obs[:, :, t] is o_t (index 0 unused: b_0 comes from the initial state).
    theta (D,) or (N, D); sigma_a () or (2,) shared, (N,) or (N, 2) per trial. Returns (N, L), or
    (N, L, T+1) per row with per_step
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
    sigma, params, theta_unit = sorted_parameters(model, theta, sigma_a, order)
    belief = initial_pose(states, model.spec)  # one node per trial: (N, 1, ·)
    terms: list[torch.Tensor | None] = [
        policy_log_prob(model, belief, 0, theta_unit, actions[:, 0].unsqueeze(1), sigma).expand(n, L)
    ]
    pending: list[_PendingRow] = []

    def flush() -> None:
        """The pending rows' action terms in one actor pass (the belief recursion is sequential in t,
        the actor is not: one pass over many rows instead of one per row)."""
        if not pending:
            return
        steps = torch.cat([torch.full((len(r.trial), 1), r.t, dtype=torch.long, device=obs.device) for r in pending])
        trial = torch.cat([r.trial for r in pending])
        beliefs = B.PoseBelief(*(torch.cat(parts) for parts in zip(*(r.belief for r in pending))))
        term = policy_log_prob(
            model,
            beliefs,
            steps,
            rows_of(theta_unit, trial),
            actions[trial, steps[:, 0]].unsqueeze(1),
            rows_of(sigma, trial),
        )  # (R, 1)
        for r, row_term in zip(pending, term.split([len(r.trial) for r in pending])):
            if not noise:
                row_term = row_term + observation_log_prob(r.o_t, r.state, r.params)
            terms[r.t] = torch.nn.functional.pad(row_term[:, 0][r.node], (0, 0, 0, n - r.running))  # (N, L)
        pending.clear()

    for t, (n_t, row) in enumerate(zip(tree.running[1:], tree.rows), start=1):
        if row is None:
            terms.append(torch.zeros((n, L), dtype=obs.dtype, device=obs.device))
            continue
        terms.append(None)  # flush fills it in
        first, parent, trial, node = row
        p_t = B.AgentParams(*(rows_of(x, trial) for x in params))  # each (R or 1, 1)
        o_t = obs[:n_t, :, t].reshape(-1, 1, 2)[first]  # (R, 1, 2)
        state = states[trial, t].unsqueeze(1)  # (R, 1, 5)
        if noise:
            o_t = state[..., B.V : B.W + 1] + observation_std(p_t) * o_t
        belief = B.predict_update_pose(
            B.PoseBelief(*(x[parent] for x in belief)), actions[trial, t - 1].unsqueeze(1), o_t, p_t, model.dt
        )
        pending.append(_PendingRow(t, n_t, trial, node, belief, o_t, state, p_t))
        if sum(len(r.trial) for r in pending) >= ACTOR_ROWS:
            flush()
    flush()
    out = torch.stack(cast(list[torch.Tensor], terms), -1)  # flush filled in every None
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


def trial_chunks(
    trials: Trials, obs: torch.Tensor, order: torch.Tensor | None = None, chunk_rows: int = CHUNK_ROWS
) -> Iterator[tuple[torch.Tensor, Trials, torch.Tensor]]:
    """(trial indices, those trials without padding columns, their draws) in chunks of about
    chunk_rows trials × particles, taking the trials in `order` (default: as given)."""
    order = torch.arange(trials.n) if order is None else order
    for idx in torch.split(order, max(1, chunk_rows // obs.shape[1])):
        sub = trials.subset(idx).trimmed()
        yield idx, sub, obs[idx, :, : sub.mask.shape[1]]


class DrawChunk(NamedTuple):
    trials: Trials  # a chunk of the trials, without padding columns
    obs: torch.Tensor  # their draws (n, L, T+1, 2)
    tree: PrefixTree  # the draws' prefix tree
    # The field shadows tuple.index, which mypy reports as an incompatible override (python/mypy#4507).
    index: torch.Tensor  # type: ignore[assignment]  # (n,) long: the chunk's trials among all of them


def draw_chunks(trials: Trials, obs: torch.Tensor, chunk_rows: int = CHUNK_ROWS) -> list[DrawChunk]:
    """The trials and their draws obs in chunks of about chunk_rows trials × particles, trials of
    similar length together (so the shrinking batch still pays off), each with its prefix tree:
    what backward_in_chunks runs on, built once for all of an M-step's gradient evaluations."""
    order = torch.argsort(trials.lengths, descending=True, stable=True)
    return parallel.map(
        lambda c: DrawChunk(c[1], c[2], prefix_tree(c[1], c[2]), c[0]), trial_chunks(trials, obs, order, chunk_rows)
    )


def backward_in_chunks(
    model: PolicyModel,
    chunks: list[DrawChunk],
    theta_fn: Callable[[], torch.Tensor],
    sigma_fn: Callable[[], torch.Tensor],
    scale: float,
    noise: bool = False,
) -> float:
    """Backpropagate scale · Σ_n mean_l complete_log_likelihood chunk by chunk over trials
    (chunks from draw_chunks).

    The parameters behind theta_fn (θ (D,), or (N, D) a row per trial) and sigma_fn (σ_a () or
    (2,), or a row per trial) accumulate .grad as if the whole sum had been differentiated at once, but peak memory is
    one chunk's graph per thread: each chunk's gradient with respect to θ and σ_a (over
    parallel.map's threads), summed in the chunks' order, then one backward through theta_fn and
    sigma_fn. Rows per trial let one pass serve several fits at once (see inverse._em_runs).
    Returns the (unscaled) sum. noise: the draws are standardised noise (see complete_log_likelihood).
    """
    theta, sigma = theta_fn(), sigma_fn()
    n = sum(len(c.index) for c in chunks)
    per_trial = [theta.dim() == 2 and theta.shape[0] == n, sigma_per_trial(sigma, n)]

    def rows(x: torch.Tensor, own: bool, chunk: DrawChunk) -> torch.Tensor:
        return (x.detach()[chunk.index] if own else x.detach()).requires_grad_(True)

    def chunk_gradient(chunk: DrawChunk) -> tuple[float, torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            th, sg = rows(theta, per_trial[0], chunk), rows(sigma, per_trial[1], chunk)
            q = (
                complete_log_likelihood(model, chunk.trials, th, sg, chunk.obs, noise=noise, tree=chunk.tree)
                .mean(1)
                .sum()
            )
            g_theta, g_sigma = torch.autograd.grad(q, (th, sg))
        return float(q.detach()), g_theta, g_sigma

    parts = parallel.map(chunk_gradient, chunks)
    if not parts:
        return 0.0

    def summed(i: int, x: torch.Tensor, own: bool) -> torch.Tensor:
        if not own:
            return scale * torch.stack([cast(torch.Tensor, p[i]) for p in parts]).sum(0)  # i: 1 or 2, a gradient
        g = torch.zeros_like(x)
        for chunk, p in zip(chunks, parts):
            g[chunk.index] = p[i]  # each trial is in one chunk
        return scale * g

    ends = [
        (x, summed(i, x, own)) for i, x, own in ((1, theta, per_trial[0]), (2, sigma, per_trial[1])) if x.requires_grad
    ]
    if ends:
        torch.autograd.backward(*cast("tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]", zip(*ends)))
    return sum(p[0] for p in parts)


def prior_observations(
    model: PolicyModel, trials: Trials, theta: torch.Tensor, L: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """o_t ~ O(o_t | s_t; θ) independently (the published estimator's samples): (N, L, T+1, 2)."""
    n, T1 = trials.mask.shape
    std = observation_std_per_trial(model, theta, n)
    noise = torch.randn((n, L, T1, 2), generator=generator, dtype=trials.states.dtype, device=trials.states.device)
    return trials.states[:, :, B.V : B.W + 1].unsqueeze(1) + std * noise


def standardised_noise(model: PolicyModel, trials: Trials, theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """ε = (o − (v, w)) / σ_obs(θ) for draws obs (N, L, T+1, 2) made at θ (D,) or (N, D): the
    draws in the form complete_log_likelihood(..., noise=True) takes (zero on padding rows)."""
    std = observation_std_per_trial(model, theta, trials.n)
    eps = (obs - trials.states[:, :, B.V : B.W + 1].unsqueeze(1)) / std
    return eps * trials.mask[:, None, :, None]
