"""The inverse: which internal model θ makes recorded behaviour rational.

    from models.inference import fit, FitOptions
    result = fit(ensemble, trials, FitOptions(fixed={"action_cost_w": 0.1}))

The phases (see models.inference.pipeline): multi-start EM on a subset of the trials, the sensory
check, Fisher scoring to the maximum, refinement and Laplace intervals on the intervals' own
filters, the warnings. Each mechanism has a design note under docs/design/.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from models.inference.options import EM_ITERATIONS, PARTICLES, PARTICLES_HELP, FitCancelled, FitOptions, Tuning

if TYPE_CHECKING:
    from models.inference.bootstrap import parametric_bootstrap, simulate_like
    from models.inference.pipeline import fit
    from models.inference.result import FitResult

# The machinery is imported when first used: the options (plain Python) are what the command line
# needs to build its help, and the lab's client commands should not pay for torch.
_LAZY = {
    "fit": "models.inference.pipeline",
    "FitResult": "models.inference.result",
    "parametric_bootstrap": "models.inference.bootstrap",
    "simulate_like": "models.inference.bootstrap",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


__all__ = [
    "EM_ITERATIONS",
    "PARTICLES",
    "PARTICLES_HELP",
    "FitCancelled",
    "FitOptions",
    "FitResult",
    "Tuning",
    "fit",
    "parametric_bootstrap",
    "simulate_like",
]
