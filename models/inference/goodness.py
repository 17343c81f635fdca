"""Goodness of fit: does the model explain these data as well as it explains its own behaviour?

A fit always finds a best θ̂, even for data its networks cannot explain (another agent, another
task, a recording fault). The check (see docs/design/goodness-of-fit.md): simulate the model at θ̂
with the dataset's own trial starts, filter the simulated trials exactly as the data's
log-likelihood was filtered, and compare per time step. Per trial, so the worst trials are named.
And estimates on the edge of the prior box, where the likelihood may peak outside the ensemble's
training support.
"""

from __future__ import annotations

import math

import torch

from models.agent.ensemble import model_policy
from models.data.trials import Trials, from_rollout
from models.inference.filtering import run_filter
from models.inference.options import FitOptions
from models.inference.parameters import Parameters
from models.inference.policy import PolicyModel
from models.runtime import parallel
from models.task.env import rollout

# How far below its simulated distribution (in standard deviations) the data's log-likelihood
# must lie for the fit to warn, overall and for a trial to be named.
MISFIT_Z = 3.0
# The box-edge test: |θ in the unit box| beyond this (1 % of the box's width from an edge).
EDGE_UNIT = 0.98
WORST_TRIALS = 5


def simulate_model(model: PolicyModel, trials: Trials, params: Parameters, generator: torch.Generator) -> Trials:
    """Trials simulated by the model at the parameters, from the recorded trials' starts."""
    start = trials.states[:, 0].clone()
    theta = params.theta().detach().to(start.dtype).expand(trials.n, -1).clone()
    policy = model_policy(model.actor, params.sigma().detach(), generator)
    out = rollout(model.spec, policy, theta, start, generator, record=True)
    assert out.states is not None and out.actions is not None  # recorded (record=True)
    return from_rollout(out.states, out.actions, out.steps, out.stopped, trials.ids)


def goodness_of_fit(
    model: PolicyModel,
    trials: Trials,
    params: Parameters,
    data_per_trial: torch.Tensor,
    particles: int,
    options: FitOptions,
    gen: torch.Generator,
) -> dict:
    """The data's per-trial log-likelihoods (N,) at θ̂ (from a filter of `particles`) against those
    of R replicates simulated at θ̂ with the same starts, filtered alike.

    Per step: m̄ = the simulations' log-likelihood per row and v̂ its variance per row (from each
    simulated trial's deviation from T m̄, which grows like its rows T). The data's total is
    compared with T_data m̄, its sd √(v̂ T_data (1 + T_data / T_sim)) (the second term for m̄'s own
    error); a trial with z_n = (ℓ_n − T_n m̄) / √(v̂ T_n) below −MISFIT_Z is among the worst."""
    replicates = options.tuning.goodness_replicates
    gens = parallel.generators(gen, replicates)

    def replicate(r: int) -> tuple[torch.Tensor, torch.Tensor]:
        sim = simulate_model(model, trials, params, gens[r])
        pf = run_filter(
            model,
            sim,
            params.theta().detach(),
            params.sigma().detach(),
            particles,
            gens[r],
            options,
            shard_trials=sim.n,
        )
        return pf.log_marginal.double(), sim.lengths.double()

    sims = parallel.map(replicate, range(replicates))
    sim_ll = torch.cat([s[0] for s in sims])
    sim_rows = torch.cat([s[1] for s in sims])
    per_row = float(sim_ll.sum() / sim_rows.sum())
    per_row_var = float(((sim_ll - sim_rows * per_row) ** 2).sum() / sim_rows.sum())
    rows = trials.lengths.double()
    data_ll = data_per_trial.double()
    expected = float(rows.sum()) * per_row
    total = float(data_ll.sum())
    sd = math.sqrt(max(per_row_var, 1e-300) * float(rows.sum()) * (1.0 + float(rows.sum() / sim_rows.sum())))
    z_trial = trial_z(data_ll, rows, per_row, per_row_var)
    worst = torch.argsort(z_trial)[:WORST_TRIALS]
    ids = trials.ids if trials.ids is not None else list(range(1, trials.n + 1))
    return {
        "log_likelihood": total,
        "expected": expected,
        "difference": total - expected,
        "sd": sd,
        "z": (total - expected) / sd,
        "per_row": {"simulated_mean": per_row, "simulated_variance": per_row_var},
        "replicates": replicates,
        "particles": particles,
        "trials_below": int((z_trial < -MISFIT_Z).sum()),
        "worst_trials": [
            {"trial": _plain(ids[i]), "z": float(z_trial[i]), "log_likelihood": float(data_ll[i]), "rows": int(rows[i])}
            for i in worst.tolist()
            if float(z_trial[i]) < -MISFIT_Z
        ],
    }


def trial_z(log_likelihood: torch.Tensor, rows: torch.Tensor, per_row: float, per_row_var: float) -> torch.Tensor:
    """Each trial's z_n = (ℓ_n − T_n m̄) / √(v̂ T_n): its log-likelihood ℓ_n against what the model's
    own behaviour gives for as many rows T_n (m̄, v̂: goodness_of_fit's `per_row` simulated mean and
    variance). Below −MISFIT_Z a trial is among the worst."""
    return (log_likelihood - rows * per_row) / (per_row_var * rows).clamp_min(1e-300).sqrt()


def box_edges(params: Parameters) -> list[dict]:
    """The free components whose estimate sits on an edge of the prior box (within 1 % of its width)."""
    spec = params.spec
    theta = params.theta().detach()
    unit = spec.theta_to_unit(theta)
    out = []
    for i in params.free_idx:
        u = float(unit[i])
        if abs(u) > EDGE_UNIT:
            c = spec.theta[i]
            out.append(
                {
                    "name": c.name,
                    "edge": "upper" if u > 0 else "lower",
                    "value": float(theta[i]),
                    "box": [c.low, c.high],
                }
            )
    return out


def goodness_warnings(report: dict | None, edges: list[dict]) -> list[str]:
    """What a lab should be told: a misfit beyond MISFIT_Z, and each estimate on an edge of the box.
    `report` may hold only the box edges (no simulated replicates: goodness_replicates = 0)."""
    out = []
    report = report or {}
    z = report.get("z")
    if z is not None and z < -MISFIT_Z:
        named = ", ".join(str(t["trial"]) for t in report["worst_trials"])
        out.append(
            f"the model explains these data worse than its own simulated behaviour: ln p̂ is "
            f"{-report['difference']:.0f} below what data simulated at θ̂ with the same starts would give "
            f"({report['z']:.1f} sd); {report['trials_below']} trials lie below −{MISFIT_Z:g} sd"
            + (f" (worst: {named})" if named else "")
            + "; the intervals assume the model is right. On data from networks of the recipe this marked fits "
            "whose search had stopped in a worse basin than the truth's: refit from more starts (options.starts) "
            "or from another start; if it stays, check those trials, the data's units and world, or whether this "
            "task family describes the animal"
        )
    for e in edges:
        out.append(
            f"{e['name']} = {e['value']:.4g} sits on the {e['edge']} edge of the prior box "
            f"[{e['box'][0]:g}, {e['box'][1]:g}]: the likelihood may be highest outside the ensemble's "
            f"training support, and its interval is cut at the edge"
        )
    return out


def _plain(x):
    return x.item() if hasattr(x, "item") else x
