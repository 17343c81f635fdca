"""Groups of animals: a hierarchical model over per-subject fits.

Each cell (one subject, or one subject in one condition) is fitted on its own by the single-subject
inverse (models.inference.fit: particle filter, scoring, Laplace intervals with the between-network
part). The cell's Laplace summary, θ̂ and its covariance, moved to the population scale y = g(θ)
(logit of the prior box for bounded components, ln θ for log-uniform ones), stands for the cell's
likelihood. The population model on that scale, per component:

    random:  y_sc = μ + β_c + b_s + e_sc,   b_s ~ N(0, σ²),   e_sc ~ N(0, V_sc)
    shared:  y_sc = μ + β_c + e_sc          (one value for all subjects: σ = 0)
    fixed:   held at a value in every cell fit (not estimated)

β_c is a shift per condition, for the components named in `effects` (0 for the reference
condition and for every other component). The subject effect b_s is the same in each of its cells,
so a subject seen in two conditions contributes its within-subject contrast. With Gaussian cell
summaries the marginal likelihood of (μ, σ, β) is Gaussian and exact, so the EM over subjects
reduces to maximising it directly; the E-step's posterior of each subject (the shrunk estimate) is
closed form. Intervals: Wald on μ and β (90 %), profile likelihood on σ (it handles σ near 0, where
Wald fails), a likelihood-ratio test of "no effect" per effect component. docs/design/group-fits.md
has the model, its assumptions and the evidence.

Example::

    cells = [Cell.from_result(spec, "m1", None, result_json) for result_json in per_subject_results]
    group = fit_group(spec, cells, GroupModel(roles={"gain_v": "shared"}))
    group.population["goal_radius"]["mean"]

References: the normal-normal random-effects model with known within-unit variances (DerSimonian &
Laird 1986; Raudenbush & Bryk 2002, ch. 3); the Laplace-summary EM for computational models of
behaviour (Huys et al. 2011, PLoS Comput Biol 7: e1002028).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import torch

from models.inference.compare import chi2_sf
from models.inference.intervals import student_t_quantile
from models.inference.result import json_safe
from models.task.spec import TaskSpec, ThetaComponent

ROLES = ("random", "shared", "fixed")
PROFILE_90 = 2.705543454095404  # χ²₁ quantile of 0.90: the profile interval's deviance
EDGE = 1e-4  # a bounded θ̂ closer than this (as a fraction of the box) to an edge is moved in
MIN_LOG_SPREAD = -12.0  # ln σ below this is σ = 0 for every purpose here


class GroupModel(NamedTuple):
    """What the lab chooses about a group fit.

    roles: per θ component "random" (the default), "shared" or "fixed"; a fixed one is held at
        `fixed[name]` in every cell fit.
    effects: components with a shift per condition (random or shared ones).
    reference: the condition the shifts are relative to (None: the first in the cells' order).
    """

    roles: Mapping[str, str] = {}
    effects: tuple[str, ...] = ()
    reference: str | None = None

    def role(self, name: str) -> str:
        return self.roles.get(name, "random")


def to_population_scale(c: ThetaComponent, theta: float) -> tuple[float, float]:
    """y = g(θ) and dy/dφ, φ the cell fit's own scale (θ, or ln θ for log-uniform components)."""
    if c.log:
        return math.log(theta), 1.0
    p = min(max((theta - c.low) / (c.high - c.low), EDGE), 1.0 - EDGE)
    return math.log(p / (1.0 - p)), 1.0 / ((c.high - c.low) * p * (1.0 - p))


def from_population_scale(c: ThetaComponent, y: float) -> float:
    if c.log:
        return math.exp(min(max(y, math.log(c.low)), math.log(c.high)))
    return c.low + (c.high - c.low) / (1.0 + math.exp(-max(min(y, 700.0), -700.0)))


@dataclass(frozen=True)
class Cell:
    """One independent fit's Laplace summary on the population scale."""

    subject: str
    condition: str | None
    names: tuple[str, ...]  # the fit's free components, in its order
    estimate: torch.Tensor  # (F,) y = g(θ̂)
    covariance: torch.Tensor  # (F, F) on the population scale
    result: Mapping[str, Any]  # the fit's result JSON (estimates, intervals_90, converged, warnings)

    @classmethod
    def from_result(cls, spec: TaskSpec, subject: str, condition: str | None, result: Mapping[str, Any]) -> Cell:
        """From a fit's result JSON (FitResult.to_json): its estimates, std_errors (fit scale) and
        correlation over `free`. A fit without intervals cannot stand in a group."""
        names = tuple(result["free"])
        se, corr = result.get("std_errors") or {}, result.get("correlation")
        if not names or any(se.get(n) is None for n in names) or not corr:
            raise ValueError(f"subject {subject!r}: its fit has no intervals (fit it with uncertainty)")
        y, slope = zip(*(to_population_scale(spec.theta[spec.index(n)], float(result["estimates"][n])) for n in names))
        d = torch.tensor(slope, dtype=torch.float64) * torch.tensor([float(se[n]) for n in names], dtype=torch.float64)
        cov = torch.tensor(corr, dtype=torch.float64) * d.unsqueeze(0) * d.unsqueeze(1)
        cov = 0.5 * (cov + cov.T) + 1e-9 * torch.eye(len(names), dtype=torch.float64)
        return cls(subject, condition, names, torch.tensor(y, dtype=torch.float64), cov, result)


class _Layout:
    """The population parameters as one vector x: μ (F), ln σ of the random components (R), and β
    (E effect components × C−1 non-reference conditions)."""

    def __init__(self, names: Sequence[str], model: GroupModel, conditions: Sequence[str | None]):
        self.names = list(names)
        self.random = [j for j, n in enumerate(names) if model.role(n) == "random"]
        self.effects = [self.names.index(n) for n in model.effects]
        reference = model.reference if model.reference is not None else conditions[0]
        self.conditions = [reference, *[c for c in conditions if c != reference]]
        self.f, self.r, self.e, self.c = len(names), len(self.random), len(self.effects), len(self.conditions) - 1
        self.size = self.f + self.r + self.e * self.c

    def mu(self, x: torch.Tensor) -> torch.Tensor:
        return x[: self.f]

    def log_spread(self, x: torch.Tensor) -> torch.Tensor:
        return x[self.f : self.f + self.r].clamp_min(MIN_LOG_SPREAD)

    def beta(self, x: torch.Tensor) -> torch.Tensor:
        return x[self.f + self.r :].reshape(self.e, self.c)

    def variance(self, x: torch.Tensor) -> torch.Tensor:
        """(F,) σ² per component, 0 for shared ones."""
        out = torch.zeros(self.f, dtype=x.dtype)
        return out.index_put((torch.tensor(self.random, dtype=torch.long),), (2 * self.log_spread(x)).exp())

    def design(self, condition: str | None) -> torch.Tensor:
        """(F, E·C) the map from β to the shift of a cell in this condition."""
        out = torch.zeros(self.f, self.e * self.c, dtype=torch.float64)
        level = self.conditions.index(condition)
        if level:
            for k, j in enumerate(self.effects):
                out[j, k * self.c + level - 1] = 1.0
        return out

    def beta_index(self, effect: int) -> list[int]:
        start = self.f + self.r + effect * self.c
        return list(range(start, start + self.c))


class _Subjects:
    """The cells stacked by subject, batched over the subjects with the same number of cells n: per
    batch y (S, n·F), blockdiag(V_sc) (S, n·F, n·F) and the β design (S, n·F, E·C), each subject's
    cells in a row."""

    def __init__(self, cells: Sequence[Cell], layout: _Layout):
        by_subject: dict[str, list[Cell]] = {}
        for cell in cells:
            by_subject.setdefault(cell.subject, []).append(cell)
        self.subjects = list(by_subject)
        self.batches = []  # (subject names, y, V, X, the cells)
        for n in sorted({len(v) for v in by_subject.values()}):
            names = [s for s, v in by_subject.items() if len(v) == n]
            group = [by_subject[s] for s in names]
            y = torch.stack([torch.cat([c.estimate for c in g]) for g in group])
            v = torch.stack([torch.block_diag(*[c.covariance for c in g]) for g in group])
            x = torch.stack([torch.cat([layout.design(c.condition) for c in g]) for g in group])
            self.batches.append((names, y, v, x, group))


def _fixed_design(layout: _Layout, design: torch.Tensor) -> torch.Tensor:
    """(S, n·F, F + E·C): the map from (μ, β) to the cells' means."""
    s, nf, _ = design.shape
    eye = torch.eye(layout.f, dtype=design.dtype).repeat(nf // layout.f, 1).expand(s, nf, layout.f)
    return torch.cat([eye, design], dim=-1)


def log_likelihood(x: torch.Tensor, layout: _Layout, data: _Subjects, reml: bool = False) -> torch.Tensor:
    """ln p(cell summaries | μ, σ, β): the marginal likelihood, each subject's b_s integrated out.
    A subject's n cells are jointly Gaussian with covariance C_s = blockdiag(V_sc) + 1 1ᵀ ⊗ diag(σ²).
    reml: the restricted likelihood instead (− ½ ln det Σ_s X_sᵀ C_s⁻¹ X_s added), whose maximum in
    σ does not shrink the spreads by the degrees of freedom μ and β use (Patterson & Thompson 1971)."""
    mu, beta, variance = layout.mu(x), layout.beta(x).reshape(-1), layout.variance(x)
    total = x.new_zeros(())
    information = x.new_zeros((layout.f + layout.e * layout.c,) * 2)
    for _, y, v, design, _ in data.batches:
        n = y.shape[1] // layout.f
        residual = y - mu.repeat(n) - design @ beta  # (S, n·F)
        cov = v + torch.kron(torch.ones((n, n), dtype=x.dtype), torch.diag(variance))
        chol = torch.linalg.cholesky(cov)
        z = torch.linalg.solve_triangular(chol, residual.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        total = total - 0.5 * ((z * z).sum(-1) + logdet + y.shape[1] * math.log(2 * math.pi)).sum()
        if reml:
            w = torch.linalg.solve_triangular(chol, _fixed_design(layout, design), upper=False)
            information = information + (w.transpose(-1, -2) @ w).sum(0)
    if reml:
        total = total - 0.5 * torch.logdet(information)
    return total


def fixed_effects_covariance(x: torch.Tensor, layout: _Layout, data: _Subjects) -> torch.Tensor:
    """(F + E·C)²: the covariance of the generalised least squares (μ̂, β̂) at these spreads,
    (Σ_s X_sᵀ C_s⁻¹ X_s)⁻¹."""
    variance = layout.variance(x)
    information = x.new_zeros((layout.f + layout.e * layout.c,) * 2)
    for _, y, v, design, _ in data.batches:
        n = y.shape[1] // layout.f
        cov = v + torch.kron(torch.ones((n, n), dtype=x.dtype), torch.diag(variance))
        xd = _fixed_design(layout, design)
        information = information + (xd.transpose(-1, -2) @ torch.linalg.solve(cov, xd)).sum(0)
    return torch.linalg.pinv(information, hermitian=True)


def _maximise(
    x0: torch.Tensor, layout: _Layout, data: _Subjects, reml: bool, held: Mapping[int, float] | None = None
) -> tuple[torch.Tensor, float]:
    """The maximum over x with the entries in `held` fixed at their values: (x̂, ln L at x̂)."""
    held = held or {}
    free = [i for i in range(layout.size) if i not in held]
    base = x0.clone()
    for i, value in held.items():
        base[i] = value
    z = base[free].clone().requires_grad_(True)
    optimiser = torch.optim.LBFGS(
        [z], max_iter=500, tolerance_grad=1e-9, tolerance_change=1e-12, line_search_fn="strong_wolfe"
    )

    def full(z: torch.Tensor) -> torch.Tensor:
        return base.index_put((torch.tensor(free, dtype=torch.long),), z)

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        loss = -log_likelihood(full(z), layout, data, reml)
        loss.backward()
        return loss

    optimiser.step(closure)
    with torch.no_grad():
        x = full(z.detach())
        return x, float(log_likelihood(x, layout, data, reml))


def _start(layout: _Layout, data: _Subjects) -> torch.Tensor:
    """μ at the precision-weighted mean of the cells, σ at their spread, β at 0."""
    y = torch.cat([b[1].reshape(-1, layout.f) for b in data.batches])
    v = torch.cat([b[2].diagonal(dim1=-2, dim2=-1).reshape(-1, layout.f) for b in data.batches])
    w = 1.0 / v
    mu = (w * y).sum(0) / w.sum(0)
    spread = y.std(0, unbiased=False).clamp_min(1e-2) if len(y) > 1 else torch.full((layout.f,), 0.5)
    return torch.cat([mu, spread[layout.random].log(), torch.zeros(layout.e * layout.c, dtype=torch.float64)])


def _profile_interval(
    x_hat: torch.Tensor, best: float, i: int, layout: _Layout, data: _Subjects
) -> tuple[float, float]:
    """The 90 % profile interval of x[i] (a ln σ) on the restricted likelihood: where the deviance
    reaches χ²₁(0.9); the lower end is MIN_LOG_SPREAD (σ = 0) when even σ → 0 stays inside."""

    def deviance(value: float) -> float:
        _, ll = _maximise(x_hat, layout, data, True, {i: value})
        return 2 * (best - ll)

    centre = float(x_hat[i])
    ends = []
    for direction in (-1.0, 1.0):
        inside, step = centre, 0.25
        outside = None
        while abs(inside + direction * step - centre) < 14:
            trial = inside + direction * step
            if deviance(trial) > PROFILE_90:
                outside = trial
                break
            inside, step = trial, step * 2
        if outside is None:  # never left: unbounded on this side (within the search)
            ends.append(MIN_LOG_SPREAD if direction < 0 else inside)
            continue
        for _ in range(8):
            middle = 0.5 * (inside + outside)
            if deviance(middle) > PROFILE_90:
                outside = middle
            else:
                inside = middle
        ends.append(max(0.5 * (inside + outside), MIN_LOG_SPREAD))
    return ends[0], ends[1]


@dataclass
class GroupFit:
    """A hierarchical fit's result; `to_json` is its one JSON form."""

    model: GroupModel
    components: dict[str, dict]  # role and population scale per component
    population: dict[str, dict]
    effects: dict[str, dict]
    subjects: list[dict]
    conditions: list[str | None]
    log_likelihood: float  # the restricted log-likelihood at the estimate
    warnings: list[str] = field(default_factory=list)

    def to_json(self, **context: Any) -> dict:
        out = {
            "model": {
                "roles": dict(self.model.roles),
                "effects": list(self.model.effects),
                "reference": self.conditions[0],
            },
            "components": self.components,
            "population": self.population,
            "effects": self.effects,
            "subjects": self.subjects,
            "conditions": self.conditions,
            "log_likelihood": self.log_likelihood,
            "warnings": self.warnings,
        }
        return json_safe({**context, **out})


def check_model(spec: TaskSpec, model: GroupModel, conditions: Sequence[str | None]) -> None:
    """ValueError naming what is wrong with a group model (before any fit runs)."""
    for name, role in model.roles.items():
        spec.index(name)  # unknown names raise KeyError
        if role not in ROLES:
            raise ValueError(f"roles.{name}: {role!r} is not one of {', '.join(ROLES)}")
    if len(set(model.effects)) != len(model.effects):
        raise ValueError("effects: a component is named twice")
    for name in model.effects:
        spec.index(name)
        if model.role(name) == "fixed":
            raise ValueError(f"effects: {name} is fixed; a fixed component cannot shift with the condition")
    if model.effects and len(set(conditions)) < 2:
        raise ValueError("effects need at least two conditions in the data")
    if model.reference is not None and model.reference not in conditions:
        raise ValueError(f"reference: no condition {model.reference!r} in the data")
    if all(model.role(n) == "fixed" for n in spec.theta_names):
        raise ValueError("roles: every component is fixed; nothing to fit")


def fit_group(spec: TaskSpec, cells: Sequence[Cell], model: GroupModel = GroupModel()) -> GroupFit:
    """The population (μ, σ, condition shifts) and the shrunk per-cell estimates from independent
    cell fits, each with the components the model does not fix free.

    spec: the ensemble's task (its prior box defines the population scale).
    cells: one per (subject, condition) fit, from Cell.from_result.
    model: the roles of the components and the effects (see GroupModel).
    """
    if not cells:
        raise ValueError("a group fit needs cells")
    names = [n for n in spec.theta_names if model.role(n) != "fixed"]
    for cell in cells:
        if list(cell.names) != names:
            raise ValueError(
                f"subject {cell.subject!r}: its fit has free {', '.join(cell.names)}; the group model needs "
                f"{', '.join(names)}"
            )
    conditions = list(dict.fromkeys(c.condition for c in cells))
    check_model(spec, model, conditions)
    layout = _Layout(names, model, conditions)
    data = _Subjects(cells, layout)
    x_hat, best = _maximise(_start(layout, data), layout, data, reml=True)
    # (μ, β) by generalised least squares at the REML spreads; t quantiles with S − 1 degrees of
    # freedom, for the spreads are estimated from S subjects (Hartung & Knapp 2001).
    cov = fixed_effects_covariance(x_hat, layout, data)
    quantile = student_t_quantile(0.95, max(len(data.subjects) - 1, 1))
    warnings = []
    if len(data.subjects) < 5:
        warnings.append(f"{len(data.subjects)} subjects: the population spreads are poorly determined")
    for cell in cells:
        if not cell.result.get("converged", True):
            where = f" in condition {cell.condition!r}" if cell.condition is not None else ""
            warnings.append(f"subject {cell.subject!r}{where}: its own fit did not converge; its summary may mislead")

    components = {
        n: {"role": model.role(n), "scale": "log" if spec.theta[spec.index(n)].log else "logit"}
        for n in spec.theta_names
    }
    population: dict[str, dict] = {}
    for j, n in enumerate(names):
        c = spec.theta[spec.index(n)]
        mu, se = float(x_hat[j]), float(cov[j, j].clamp_min(0).sqrt())
        entry = {
            "mean": from_population_scale(c, mu),  # the population's median animal, θ scale
            "interval_90": [
                from_population_scale(c, mu - quantile * se),
                from_population_scale(c, mu + quantile * se),
            ],
            "scale_mean": mu,
            "scale_se": se,
        }
        if j in layout.random:
            i = layout.f + layout.random.index(j)
            low, high = _profile_interval(x_hat, best, i, layout, data)
            spread = math.exp(float(x_hat[i]))
            entry["spread"] = 0.0 if float(x_hat[i]) <= MIN_LOG_SPREAD else spread
            entry["spread_interval_90"] = [0.0 if low <= MIN_LOG_SPREAD else math.exp(low), math.exp(high)]
        population[n] = entry

    effects: dict[str, dict] = {}
    for k, j in enumerate(layout.effects):
        n = names[j]
        c = spec.theta[spec.index(n)]
        idx = layout.beta_index(k)
        # The test of "no effect" compares likelihoods, not restricted ones: those of models with
        # different fixed effects are not comparable.
        full, unrestricted = _maximise(x_hat, layout, data, reml=False)
        _, reduced = _maximise(full, layout, data, False, {i: 0.0 for i in idx})
        statistic = max(2 * (unrestricted - reduced), 0.0)
        shifts = {}
        for level, i in zip(layout.conditions[1:], idx):
            se = float(cov[i - layout.r, i - layout.r].clamp_min(0).sqrt())  # cov: (μ, β) only
            b = float(x_hat[i])
            shifts[str(level)] = {
                "shift": b,
                "interval_90": [b - quantile * se, b + quantile * se],
                "se": se,
                "median": from_population_scale(c, float(x_hat[j]) + b),
            }
        effects[n] = {
            "reference": layout.conditions[0],
            "shifts": shifts,
            "test": {"statistic": statistic, "df": layout.c, "p_value": chi2_sf(statistic, layout.c)},
        }

    subjects = _shrunk(spec, names, layout, data, x_hat, cov, quantile)
    return GroupFit(model, components, population, effects, subjects, layout.conditions, best, warnings)


def _shrunk(
    spec: TaskSpec,
    names: list[str],
    layout: _Layout,
    data: _Subjects,
    x_hat: torch.Tensor,
    cov_fixed: torch.Tensor,
    quantile: float,
) -> list[dict]:
    """Each cell's posterior given the population (the E-step): b_s | y_s is Gaussian with precision
    diag(1/σ²) + Σ_c Aᵀ V_c⁻¹ A (A selects the random components); the cell's value is
    μ + X_c β + A b_s, whose variance adds the population estimate's own (μ, β)."""
    mu, beta = layout.mu(x_hat), layout.beta(x_hat).reshape(-1)
    variance = layout.variance(x_hat)
    random = torch.tensor(layout.random, dtype=torch.long)
    select = torch.eye(layout.f, dtype=torch.float64)[:, random]  # (F, R)
    out = []
    for _, _, _, _, group in data.batches:
        for cells in group:
            means = [mu + layout.design(c.condition) @ beta for c in cells]  # (F,) per cell
            precision = torch.diag(1.0 / variance[random])  # (R, R)
            weighted = torch.zeros(layout.r, dtype=torch.float64)
            for cell, mean in zip(cells, means):
                v_inv = torch.linalg.inv(cell.covariance)
                precision = precision + select.T @ v_inv @ select
                weighted = weighted + select.T @ v_inv @ (cell.estimate - mean)
            b_cov = torch.linalg.inv(precision) if layout.r else precision
            b = b_cov @ weighted
            for cell, mean in zip(cells, means):
                value = mean + select @ b
                jac = torch.cat([torch.eye(layout.f, dtype=torch.float64), layout.design(cell.condition)], dim=1)
                var = (select @ b_cov @ select.T).diagonal() + (jac @ cov_fixed @ jac.T).diagonal()
                sd = var.clamp_min(0).sqrt()
                estimates, intervals = {}, {}
                for j, n in enumerate(names):
                    comp = spec.theta[spec.index(n)]
                    estimates[n] = from_population_scale(comp, float(value[j]))
                    intervals[n] = [
                        from_population_scale(comp, float(value[j] - quantile * sd[j])),
                        from_population_scale(comp, float(value[j] + quantile * sd[j])),
                    ]
                out.append(
                    {
                        "subject": cell.subject,
                        "condition": cell.condition,
                        "estimates": estimates,
                        "intervals_90": intervals,
                        "independent": {
                            "estimates": {n: cell.result["estimates"][n] for n in names},
                            "intervals_90": {n: cell.result["intervals_90"].get(n) for n in names},
                            "converged": cell.result.get("converged"),
                        },
                    }
                )
    return out
