"""The parametric bootstrap: simulate from θ̂ with the recorded trials' starts, refit from θ̂."""

from __future__ import annotations

import time
from typing import Callable, Mapping, Sequence

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference.options import FitCancelled, FitOptions
from models.inference.pipeline import fit
from models.inference.result import FitResult


def simulate_like(
    ensemble: Ensemble,
    trials: Trials,
    theta: torch.Tensor,
    motor_noise: float | Sequence[float],
    generator: torch.Generator,
) -> Trials:
    """New trials from θ with the recorded trials' starts (and so their targets), by the inverse's
    own model of the agent (models.agent.ensemble.model_policy): motor noise σ_a (one std, or one
    per action channel), with an ensemble's spread added."""
    from models.agent.ensemble import model_policy
    from models.data.trials import from_rollout
    from models.task.env import rollout

    start = trials.states[:, 0].clone()
    sigma = torch.as_tensor(motor_noise, dtype=start.dtype).reshape(-1).expand(2)
    out = rollout(
        ensemble.spec,
        model_policy(ensemble.actor, sigma, generator),
        theta.expand(trials.n, -1).clone().to(start.dtype),
        start,
        generator,
        record=True,
    )
    assert out.states is not None and out.actions is not None  # recorded (record=True)
    return from_rollout(out.states, out.actions, out.steps, out.stopped, trials.ids)


def parametric_bootstrap(
    ensemble: Ensemble,
    trials: Trials,
    result: FitResult,
    replicates: int,
    options: FitOptions = FitOptions(),
    progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    workers: int = 1,
) -> dict:
    """Simulate from θ̂ with the same starts, refit from θ̂, B times: 90 % percentile intervals.

    The refits start at θ̂ (the question is the estimator's spread, not its search) with the same
    fixed components; each replicate has its own seed, so replicates can run anywhere in any order
    and the result does not depend on `workers` (processes, one torch thread each; 1: in this one,
    over its torch threads as fit spreads them, which gives the same bits).

    Returns the intervals, std and bias of the free components, and the refits themselves as
    `draws`: `theta` (free component → B estimates) and `motor_noise` (channel → B estimates), in
    replicate order (what models.inference.inference_data exports as draws).
    """
    if replicates < 2:
        raise ValueError("bootstrap needs at least 2 replicates")
    if workers < 1:
        raise ValueError("workers must be at least 1")
    estimates: dict[int, dict] = {}
    t0 = time.monotonic()

    def done(b: int, estimate: dict) -> None:
        estimates[b] = estimate
        if progress is not None:
            progress({"bootstrap_replicate": len(estimates), "of": replicates})

    if workers == 1:
        for b in range(replicates):
            if should_cancel is not None and should_cancel():
                raise FitCancelled("fit cancelled")
            done(b, bootstrap_replicate(ensemble, trials, result, b, options))
    else:
        _bootstrap_in_processes(ensemble, trials, result, replicates, options, workers, done, should_cancel)
    refits = [estimates[b] for b in range(replicates)]
    return summarise_bootstrap(result.theta, list(result.free), refits, time.monotonic() - t0, workers)


def summarise_bootstrap(
    theta: Mapping[str, float], free: list[str], refits: list[dict], wall_s: float, workers: int
) -> dict:
    """The bootstrap's 90 % percentile intervals, std and bias of the free components, and the refits
    as `draws`, from the refits in replicate order (bootstrap_replicate's outputs, computed here or
    as separate jobs). theta: θ̂, the point the replicates were simulated at."""
    est = torch.tensor([[r["theta"][name] for name in free] for r in refits], dtype=torch.float64)
    lo = torch.quantile(est, 0.05, dim=0)
    hi = torch.quantile(est, 0.95, dim=0)
    channels = list(refits[0]["motor_noise"]) if refits else []
    return {
        "replicates": len(refits),
        "intervals": {n: (float(lo[j]), float(hi[j])) for j, n in enumerate(free)},
        "std": {n: float(est[:, j].std()) for j, n in enumerate(free)},
        "bias": {n: float(est[:, j].mean() - float(theta[n])) for j, n in enumerate(free)},
        "wall_s": wall_s,
        "workers": workers,
        "draws": {
            "theta": {n: est[:, j].tolist() for j, n in enumerate(free)},
            "motor_noise": {c: [float(r["motor_noise"][c]) for r in refits] for c in channels},
        },
    }


def _one_thread() -> None:
    torch.set_num_threads(1)


def _bootstrap_in_processes(
    ensemble: Ensemble,
    trials: Trials,
    result: FitResult,
    replicates: int,
    options: FitOptions,
    workers: int,
    done: Callable[[int, dict], None],
    should_cancel: Callable[[], bool] | None,
) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fresh interpreter per worker (forking a process that holds torch threads is unsafe).
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_one_thread
    )
    try:
        pending = {pool.submit(bootstrap_replicate, ensemble, trials, result, b, options): b for b in range(replicates)}
        while pending:
            finished, _ = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                done(pending.pop(future), future.result())
            if pending and should_cancel is not None and should_cancel():
                raise FitCancelled("fit cancelled")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def bootstrap_replicate(
    ensemble: Ensemble,
    trials: Trials,
    result: FitResult | Mapping,
    b: int,
    options: FitOptions,
    progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> dict:
    """One replicate: simulate from θ̂, refit from θ̂. result: the fit (a FitResult, or its result as
    the API serves it: `estimates`, `motor_noise`, `fixed`); progress and should_cancel go to the
    refit. Returns the refit's θ and motor noise, named:
    {"theta": {component: value}, "motor_noise": {channel: std}}."""
    spec = ensemble.spec
    if isinstance(result, FitResult):
        theta, noise, fixed = result.theta, result.motor_noise, result.fixed
    else:
        theta, noise, fixed = result["estimates"], result["motor_noise"], result.get("fixed") or {}
    theta = {k: float(v) for k, v in theta.items()}
    gen = torch.Generator().manual_seed(options.seed * 100_003 + b + 1)
    motor = (float(noise["action_v"]), float(noise["action_w"]))
    sim = simulate_like(ensemble, trials, spec.theta_vector(theta), motor, gen)
    refit = fit(
        ensemble,
        sim,
        options.replaced(
            start=theta,
            starts=1,
            fixed={k: float(v) for k, v in fixed.items()},
            uncertainty=False,
            seed=options.seed * 100_003 + b + 1,
            sigma_a_start=motor,
        ),
        progress=progress,
        should_cancel=should_cancel,
    )
    return {"theta": refit.theta, "motor_noise": refit.motor_noise}


def recovery_replicate(
    ensemble: Ensemble,
    trials: Trials,
    fitted: dict,
    replicate: int,
    options: FitOptions = FitOptions(),
    progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_phase: Callable[[dict], None] | None = None,
) -> dict:
    """One replicate of the design check "can this design identify θ?": trials simulated at the
    fit's θ̂ and motor noise with the dataset's own starts (so its trial count, target layout and
    world), fitted as the lab's fit was (its options, from its starts, with intervals) but with the
    replicate's own seed, so replicates can run anywhere in any order.

    Parameters:
        ensemble: the fit's ensemble.
        trials: the fit's trials (only their starts and ids are used).
        fitted: the fit's result as the API serves it (`estimates`, `motor_noise`, `fixed`).
        replicate: the replicate's number b (its seed is derived from the options' seed and b).
        options: the lab's fit options.
        progress, should_cancel, on_phase: passed to models.inference.fit.

    Returns {"replicate", "seed", "estimates", "intervals", "converged", "wall_s"}.

    Example:
        rows = [recovery_replicate(ens, trials, result_json, b, options) for b in range(20)]
        summary = summarise_recovery(result_json["estimates"], result_json["free"], rows)
    """
    t0 = time.monotonic()
    spec = ensemble.spec
    seed = options.seed * 100_003 + 50_000 + replicate
    gen = torch.Generator().manual_seed(seed)
    motor = (float(fitted["motor_noise"]["action_v"]), float(fitted["motor_noise"]["action_w"]))
    truth = {k: float(v) for k, v in fitted["estimates"].items()}
    sim = simulate_like(ensemble, trials, spec.theta_vector(truth), motor, gen)
    fixed = {k: float(v) for k, v in (fitted.get("fixed") or {}).items()}
    refit = fit(
        ensemble,
        sim,
        options.replaced(fixed=fixed, seed=seed),
        progress=progress,
        should_cancel=should_cancel,
        on_phase=on_phase,
    )
    return {
        "replicate": replicate,
        "seed": seed,
        "estimates": refit.theta,
        "intervals": {k: list(v) for k, v in refit.intervals.items()},
        "converged": refit.converged,
        "wall_s": round(time.monotonic() - t0, 2),
    }


def summarise_recovery(truth: dict[str, float], free: list[str], replicates: list[dict]) -> dict:
    """Can this design identify θ? Over the replicates fitted at the truth θ̂: per free component the
    bias and spread of the estimates (also relative to the truth), their median absolute error, and
    how often the 90 % interval held the truth, with its binomial standard error (17 of 20 is a
    noisy figure: ± 8 %).

    Example:
        summarise_recovery({"gain_v": 0.4}, ["gain_v"], [{"estimates": {"gain_v": 0.41},
            "intervals": {"gain_v": [0.38, 0.44]}, "converged": True}])
    """
    per = {}
    for name in free:
        est = torch.tensor([r["estimates"][name] for r in replicates], dtype=torch.float64)
        held = [
            r["intervals"][name][0] <= truth[name] <= r["intervals"][name][1]
            for r in replicates
            if name in r["intervals"]
        ]
        bias = float(est.mean() - truth[name])
        spread = float(est.std()) if len(est) > 1 else 0.0
        coverage = sum(held) / len(held) if held else None
        per[name] = {
            "truth": truth[name],
            "bias": bias,
            "spread": spread,
            "median_abs_error": float((est - truth[name]).abs().median()),
            "relative_bias": bias / abs(truth[name]) if truth[name] else None,
            "relative_spread": spread / abs(truth[name]) if truth[name] else None,
            "coverage_90": coverage,
            "coverage_90_se": (coverage * (1 - coverage) / len(held)) ** 0.5 if coverage is not None else None,
            "held": sum(held),
            "intervals": len(held),
        }
    return {
        "replicates": len(replicates),
        "converged": sum(bool(r["converged"]) for r in replicates),
        "per_parameter": per,
    }
