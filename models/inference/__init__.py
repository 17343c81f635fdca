"""The inverse: which internal model θ makes recorded behaviour rational.

    from models.inference import fit, FitOptions
    result = fit(ensemble, trials, FitOptions(fixed={"action_cost_w": 0.1}))

The phases (see models.inference.pipeline): multi-start EM on a subset of the trials, the sensory
check, Fisher scoring to the maximum, refinement and Laplace intervals on the intervals' own
filters, the warnings. Each mechanism has a design note under docs/design/.
"""

from models.inference.bootstrap import parametric_bootstrap, simulate_like
from models.inference.options import EM_ITERATIONS, PARTICLES, PARTICLES_HELP, FitCancelled, FitOptions, Tuning
from models.inference.pipeline import fit
from models.inference.result import FitResult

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
