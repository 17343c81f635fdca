"""Experiment design: which trials to run next, at a fit's estimate.

For each candidate trial type (a target distance × bearing on a grid) the expected Fisher
information one trial of that type adds about θ, at θ̂ and the fitted motor noise: M trials of the
type are simulated by the fitted agent and their per-trial scores at θ̂ computed on two
independent sets of the particle filter's posterior draws (the Fisher identity, as the intervals
do); the information is the mean of their symmetrised cross-product (at the true θ a score has
mean 0, and independent draws keep the Monte Carlo noise out of it). The same is done for trials
like the recorded ones (their own targets, as many as were recorded): the information the
current design already gives. Motor noise is a nuisance: every information is taken for θ after
σ_a is profiled out (its Schur complement).

From these: per parameter, how many more trials of the best type (and of the recorded mix) would
halve its 90 % interval, where the interval is the data's part plus the fit's between-network
part, which more trials do not shrink (so a parameter whose uncertainty lies mostly between the
networks cannot be halved by any number of trials, and the answer says so).
docs/design/experiment-design.md has the evidence.

Example::

    plan = design(ensemble, trials, fit_json, DesignOptions(per_candidate=16))
    plan["per_parameter"]["goal_radius"]["best"]
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, NamedTuple

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference.bootstrap import simulate_like
from models.inference.intervals import uncertainty_scores
from models.inference.options import FitOptions
from models.inference.parameters import MOTOR_CHANNELS, Parameters
from models.inference.policy import PolicyModel
from models.task import belief as B

MAX_TRIALS = 100_000  # "more than this many" reads as "not reachable by more trials"


class DesignOptions(NamedTuple):
    """distances (m) × bearings (degrees) of the candidate grid; per_candidate: trials simulated
    per candidate type; particles: the filters'; seed."""

    distances: tuple[float, ...] = (1.0, 1.75, 2.5, 3.25, 4.0)
    bearings_deg: tuple[float, ...] = (-40.0, -20.0, 0.0, 20.0, 40.0)
    per_candidate: int = 16
    particles: int = 128
    seed: int = 0


def candidate_starts(distances: torch.Tensor, bearings: torch.Tensor) -> torch.Tensor:
    """(n, 5) start states with the target at these distances and bearings (firefly frame: the
    agent starts at −offset, heading 0, at rest), as models.task.env.sample_starts lays them out."""
    state = torch.zeros((len(distances), 5))
    state[:, B.PX] = -distances * torch.cos(bearings)
    state[:, B.PY] = -distances * torch.sin(bearings)
    return state


def start_shell(starts: torch.Tensor) -> Trials:
    n = starts.shape[0]
    return Trials(starts.unsqueeze(1), torch.zeros((n, 1, 2)), torch.ones((n, 1), dtype=torch.bool), list(range(n)))


def _profiled(info: torch.Tensor) -> torch.Tensor:
    """The θ block of an information matrix over (θ, ln σ_a) with σ_a profiled out."""
    f = info.shape[0] - MOTOR_CHANNELS
    a, b, c = info[:f, :f], info[:f, f:], info[f:, f:]
    return a - b @ torch.linalg.pinv(c, hermitian=True) @ b.T


def information_per_trial(
    model: PolicyModel, trials: Trials, params: Parameters, particles: int, gen: torch.Generator
) -> torch.Tensor:
    """(F, F) the expected information about the free θ (fit scale) per trial, from trials
    simulated at the parameters: the mean symmetrised cross-product of their scores on two
    independent filters, σ_a profiled out, projected onto the positive semi-definite matrices."""
    options = FitOptions().resolved()
    filtered = uncertainty_scores(model, trials, params, particles, gen, options)
    s1, s2 = filtered.scores
    info = _profiled(0.5 * (s1.T @ s2 + s2.T @ s1) / s1.shape[0])
    # A cross-product of two noisy score sets can be indefinite along weakly informed directions;
    # information is never negative, so those directions count as uninformative.
    evals, evecs = torch.linalg.eigh(0.5 * (info + info.T))
    return evecs @ torch.diag(evals.clamp_min(0)) @ evecs.T


def trials_to_reach(
    information: torch.Tensor, per_trial: torch.Tensor, between: torch.Tensor, target: torch.Tensor
) -> list[int | None]:
    """Per component k, the fewest n with [(I + n F)⁻¹]_kk + between_k² ≤ target_k (None where no n
    up to MAX_TRIALS reaches it)."""

    def variance(n: float) -> torch.Tensor:
        return torch.linalg.inv(information + n * per_trial).diagonal() + between**2

    out: list[int | None] = []
    for k in range(len(target)):
        if float(variance(MAX_TRIALS)[k]) > float(target[k]):
            out.append(None)
            continue
        low, high = 0, 1
        while float(variance(high)[k]) > float(target[k]):
            low, high = high, high * 2
        while high - low > 1:
            middle = (low + high) // 2
            low, high = (middle, high) if float(variance(middle)[k]) > float(target[k]) else (low, middle)
        out.append(high)
    return out


def design(
    ensemble: Ensemble,
    trials: Trials,
    fit: Mapping[str, Any],
    options: DesignOptions = DesignOptions(),
    progress: Callable[[int, int], None] | None = None,
    dt: float | None = None,
) -> dict:
    """The candidate types ranked by the information they add, at the fit's estimate.

    ensemble: the fit's ensemble; trials: the fit's recorded trials (their targets are the current
    design); fit: the fit's result JSON (estimates, motor_noise, free, fixed, std_errors,
    between_network); progress(done, of): after each candidate.
    Returns a JSON-ready dict: the grid; per candidate and parameter `interval_ratio`, the 90 %
    interval's width after as many more trials of the type as were recorded over its width now
    (lower is better; `recorded_mix_interval_ratio` is the same for more trials like the recorded
    ones); per parameter the best and worst type and the trials of the best, and of the recorded
    mix, that would halve the interval (None: no number of trials does).
    """
    spec = ensemble.spec
    free = list(fit["free"])
    theta = spec.theta_vector({**fit["estimates"], **fit.get("fixed", {})}, torch.float64)
    motor = fit["motor_noise"]
    sigma = (float(motor["action_v"]), float(motor["action_w"]))
    params = Parameters(spec, fit.get("fixed", {}), theta, sigma, torch.float32)
    if [spec.theta_names[i] for i in params.free_idx] != free:
        raise ValueError("the fit's free components do not match its ensemble's")
    model = PolicyModel(spec, ensemble.actor, spec.world.dt if dt is None else dt)
    gen = torch.Generator().manual_seed(options.seed)
    theta32 = params.theta().detach().float()

    def simulated(shell: Trials) -> Trials:
        return simulate_like(ensemble, shell, theta32, sigma, gen).trimmed()

    grid = [(d, b) for d in options.distances for b in options.bearings_deg]
    steps = len(grid) + 1
    recorded = simulated(start_shell(trials.states[:, 0].float()))
    current = information_per_trial(model, recorded, params, options.particles, gen)  # (F, F) per trial
    if progress:
        progress(1, steps)
    candidates = []
    for k, (d, b) in enumerate(grid):
        m = options.per_candidate
        starts = candidate_starts(torch.full((m,), d), torch.full((m,), math.radians(b)))
        info = information_per_trial(model, simulated(start_shell(starts)), params, options.particles, gen)
        candidates.append(info)
        if progress:
            progress(k + 2, steps)

    # The interval now: the data's part (the recorded design's expected information, N trials)
    # and the between-network part from the fit (which more trials leave as it is).
    n = trials.n
    # The prior box bounds every variance (a uniform prior's: width²/12 on the fit scale), so a
    # direction the data do not inform yet stays finite and adding information never widens it.
    low, high = params.phi_box()
    information = n * current + torch.diag(12.0 / (high - low) ** 2)
    between_sd = (fit.get("between_network") or {}).get("errors") or {}
    between = torch.tensor([float(between_sd.get(c, 0.0)) for c in free], dtype=torch.float64)

    def variance_after(added: torch.Tensor) -> torch.Tensor:
        return torch.linalg.inv(information + added).diagonal() + between**2

    variance_now = variance_after(torch.zeros_like(information))
    target = variance_now / 4  # half the interval's width
    # Each type scored by the interval it would leave after as many more trials of it as were
    # recorded: this weighs the information against what the data already say, correlations
    # between the parameters included (a type that only informs a direction the data pin down
    # already gains nothing).
    ratios = [(variance_after(n * info) / variance_now).sqrt() for info in candidates]  # (F,) each
    recorded_ratio = (variance_after(n * current) / variance_now).sqrt()
    rows = [
        {"distance": d, "bearing_deg": b, "interval_ratio": {c: float(r[j]) for j, c in enumerate(free)}}
        for (d, b), r in zip(grid, ratios)
    ]
    per_parameter = {}
    recorded_needed = trials_to_reach(information, current, between, target)
    for j, c in enumerate(free):
        best = min(range(len(grid)), key=lambda i: float(ratios[i][j]))
        worst = max(range(len(grid)), key=lambda i: float(ratios[i][j]))
        total = float(variance_now[j])
        needed = trials_to_reach(information, candidates[best], between, target)[j]
        per_parameter[c] = {
            "best": {"distance": grid[best][0], "bearing_deg": grid[best][1], "interval_ratio": float(ratios[best][j])},
            "worst": {
                "distance": grid[worst][0],
                "bearing_deg": grid[worst][1],
                "interval_ratio": float(ratios[worst][j]),
            },
            "recorded_mix_interval_ratio": float(recorded_ratio[j]),
            "trials_to_halve_interval": needed,
            # Why no number does: the between-network part alone exceeds half the width, or the
            # best type's trials carry too little information about it (None: some number does).
            "not_reachable_because": None
            if needed is not None
            else ("between networks" if float(between[j] ** 2) > float(target[j]) else "too little information"),
            "recorded_mix_trials_to_halve_interval": recorded_needed[j],
            "between_network_share": float(between[j] ** 2 / total) if total > 0 else None,
        }
    return {
        "estimates": {c: float(theta[spec.index(c)]) for c in free},
        "recorded_trials": n,
        "grid": {"distances": list(options.distances), "bearings_deg": list(options.bearings_deg)},
        "per_candidate": options.per_candidate,
        "particles": options.particles,
        "data_std_errors": {c: float(v) for c, v in zip(free, (variance_now - between**2).sqrt())},
        "candidates": rows,
        "per_parameter": per_parameter,
    }
