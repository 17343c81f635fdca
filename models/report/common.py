"""What every section of the report shares: its constants, the fit as the report reads it
(FitView, from the result's JSON), and small helpers for numbers and figures."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch
from matplotlib.figure import Figure

from models.inference import FitResult
from models.task.spec import TaskSpec

# model_check only where the fit has a between-network share or a goodness of fit (see model_check.py).
FIGURES = ("estimates", "model_check", "convergence", "surface", "examples", "ppc", "identifiability")
SURFACE_PARTICLES = 8  # particles per trial and grid point: the surface's scale dwarfs the estimator's noise
SURFACE_MAX_TRIALS = 200  # a deterministic, evenly spaced subset beyond this
SURFACE_MAX_ROWS = 32_768  # trial × grid point × particle rows per particle-filter call (memory bound)
EXAMPLE_PARTICLES = 32
PPC_MIN_SIMULATED = 400  # simulate the dataset's starts this many times over, up to PPC_MAX_REPLICATES
PPC_MAX_REPLICATES = 10
DATA_COLOUR, MODEL_COLOUR, BOX_COLOUR = "#222222", "#1f6fb4", "#d9d9d9"


@dataclass(frozen=True)
class FitView:
    theta: dict[str, float]
    sigma_a: float
    log_likelihood: float | None
    log_likelihood_se: float | None
    free: list[str]
    fixed: dict[str, float]
    laplace: dict[str, tuple[float, float]]
    bootstrap: dict[str, tuple[float, float]] | None
    correlation: list[list[float]] | None
    warnings: list[str]
    trace: list[dict]
    proposal: str = "linearised"
    motor_noise: dict[str, float] | None = None  # σ per action channel (action_v, action_w)
    between_network: dict | None = None  # members, errors, share (an ensemble of several networks)
    goodness_of_fit: dict | None = None  # the data against data simulated at θ̂; at_box_edge

    @classmethod
    def of(cls, result: FitResult | Mapping, proposal: str | None = None) -> "FitView":
        """The fit as the report reads it, from the result's one JSON form (`estimates`,
        `intervals_90`, …: a FitResult is read through its to_json)."""
        d = result.to_json() if isinstance(result, FitResult) else dict(result)
        theta = d["estimates"]
        boot = (d.get("bootstrap") or {}).get("intervals")
        return cls(
            theta={k: float(v) for k, v in theta.items()},
            sigma_a=float(d["sigma_a"]),
            log_likelihood=d.get("log_likelihood"),
            log_likelihood_se=d.get("log_likelihood_se"),
            free=list(d.get("free") or theta),
            fixed=dict(d.get("fixed") or {}),
            laplace={k: tuple(v) for k, v in (d.get("intervals_90") or {}).items()},
            bootstrap={k: tuple(v) for k, v in boot.items()} if boot else None,
            correlation=d.get("correlation"),
            warnings=list(d.get("warnings") or []),
            trace=list(d.get("trace") or []),
            proposal=proposal or "linearised",
            motor_noise=d.get("motor_noise"),
            between_network=d.get("between_network"),
            goodness_of_fit=d.get("goodness_of_fit"),
        )

    def theta_vector(self, spec: TaskSpec) -> torch.Tensor:
        return spec.theta_vector(self.theta)


def json_safe(value):
    """Plain JSON: numpy/torch to Python, non-finite floats to None."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})  # no URL inside the file
    return buf.getvalue()


def log_axis(ax, spec: TaskSpec, name: str, axis: str = "x") -> None:
    """Log axis for a log-uniform component."""
    if spec.theta[spec.index(name)].log:
        (ax.set_xscale if axis == "x" else ax.set_yscale)("log")


def grid(spec: TaskSpec, name: str, n: int) -> np.ndarray:
    c = spec.theta[spec.index(name)]
    if c.log:
        return np.geomspace(c.low, c.high, n)
    return np.linspace(c.low, c.high, n)


def ks_2samp(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Two-sample Kolmogorov–Smirnov statistic D and its asymptotic p-value (Stephens' correction)."""
    a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
    if len(a) == 0 or len(b) == 0:
        return float("nan"), float("nan")
    both = np.concatenate([a, b])
    d = float(np.max(np.abs(np.searchsorted(a, both, "right") / len(a) - np.searchsorted(b, both, "right") / len(b))))
    ne = len(a) * len(b) / (len(a) + len(b))
    lam = (math.sqrt(ne) + 0.12 + 0.11 / math.sqrt(ne)) * d
    if lam < 0.2:
        return d, 1.0
    p = 2.0 * sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))
    return d, float(min(1.0, max(0.0, p)))


def summary(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if len(x) == 0:
        return {"n": 0}
    return {
        "n": int(len(x)),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "median": float(np.median(x)),
        "q10": float(np.quantile(x, 0.1)),
        "q90": float(np.quantile(x, 0.9)),
    }


def ecdf(ax, x, **kw) -> None:
    x = np.sort(np.asarray(x, float))
    ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", **kw)
