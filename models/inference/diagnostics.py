"""The warnings that say a fit's intervals are not to be trusted (see
docs/design/non-convergence-warning.md and docs/design/refinement.md)."""

from __future__ import annotations

from models.inference.em import Run
from models.inference.refine import off_maximum
from models.inference.result import FitResult

REFIT_ADVICE = "refit with more iterations or particles, or check them with the parametric bootstrap"


def warn_off_maximum(result: FitResult) -> None:
    """Warn where, after refine, the score at θ̂ still says it is not the maximum of the likelihood
    as the intervals' filters (more particles than the fit's own) estimate it (off_maximum), or a
    refinement stopped before it reached that maximum. On 20 simulated agents (500 trials each,
    before refine existed) the 4 fits past that held 26 of the 48 misses of the 90 % intervals
    (statistic 89–218, steps 7–13 SE; the other 16 at most 18 and 3.4, and 85 % of their intervals
    held)."""
    at, refined = result.score_at_estimate, result.refinement
    assert at is not None  # set by laplace, which comes first
    name = off_maximum(at)
    if name is not None:
        steps = at["newton_step_over_se"]
        result.warnings.append(
            f"the estimate is not at the maximum of the likelihood as {at['particles']} particles estimate it "
            f"(score statistic {at['score_statistic']:.0f} ± {at['score_statistic_sd']:.0f}, a Newton step of "
            f"{steps[name]:+.1f} standard errors in {name}): its intervals are not to be trusted; {REFIT_ADVICE}"
        )
    elif refined is not None and not refined["reached"]:
        # Below the threshold that started the refinement is not at the maximum: on a simulated
        # agent the statistic went 74 → 35 in 3 steps and 2 of its 9 intervals held.
        result.warnings.append(
            f"the estimate was refined in {refined['steps']} steps on {at['particles']} particles but did not "
            f"reach the maximum (score statistic {refined['score_statistic'][0]:.0f} → {at['score_statistic']:.0f} "
            f"± {at['score_statistic_sd']:.0f}): its intervals are not to be trusted; {REFIT_ADVICE}"
        )


# The share of a component's variance between networks above which the fit warns.
BETWEEN_NETWORK_DOMINATES = 0.5


def warn_between_networks(result: FitResult) -> None:
    """Warn where most of a component's uncertainty comes from the networks' disagreement rather
    than from the data (see docs/design/between-network.md): more trials will not narrow it."""
    between = result.between_network
    if between is None:
        return
    names = [n for n, share in between["share"].items() if share > BETWEEN_NETWORK_DOMINATES]
    if names:
        shown = ", ".join(f"{n} ({between['share'][n]:.0%})" for n in names)
        result.warnings.append(
            f"most of the uncertainty of {shown} lies between the ensemble's {between['members']} networks, not in "
            f"the data: rational agents of this task family differ there, so more trials will not narrow it"
        )


def warn_not_converged(result: FitResult, optimizer: str, run: Run) -> None:
    """Warn where the optimizer's last run (scoring's on all the trials, or EM's under adam) stopped at
    its cap instead of at the maximum, unless the refinement reached the maximum the intervals'
    filters see. Such an estimate is not a maximum by the fit's own test, and its intervals assume
    one; the result said so only in its converged flag (benchmarks.recovery's other condition, seed
    8: 13 of 20 fits did not converge)."""
    if result.converged or (result.refinement is not None and result.refinement["reached"]):
        return
    cap = f"{run.iterations} iteration{'' if run.iterations == 1 else 's'}"
    if optimizer == "scoring":
        last = run.trace[-1] if run.trace else {}
        where = (
            f" (last score statistic {last['score_statistic']:.0f} ± {last['score_statistic_sd']:.0f})"
            if "score_statistic" in last
            else ""
        )
        how = f"scoring stopped at its cap of {cap} without landing on the maximum{where}"
    else:
        how = f"EM stopped at its cap of {cap} still gaining beyond its Monte Carlo noise"
    result.warnings.append(
        f"the fit did not converge: {how}; the estimate may be off the maximum and its intervals "
        f"are not to be trusted; {REFIT_ADVICE}"
    )
