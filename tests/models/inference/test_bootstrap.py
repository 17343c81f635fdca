"""The parametric bootstrap."""

import pytest
import torch

from models.inference import fit, parametric_bootstrap
from tests.models.inference.common import ENS, SPEC, _quick, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_bootstrap_in_processes_equals_in_process():
    """Replicates carry their own seeds: two worker processes give exactly the one-process result
    (both with one torch thread: a different thread count can change float rounding)."""
    trials = simulate({"gain_v": 1.6}, 8, seed=11)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k != "gain_v"}
    options = _quick(fixed=fixed, seed=2, max_iterations=2)
    res = fit(ENS, trials, options)
    seen = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = parametric_bootstrap(ENS, trials, res, 3, options, progress=seen.append)
    finally:
        torch.set_num_threads(threads)
    two = parametric_bootstrap(ENS, trials, res, 3, options, workers=2)
    assert [e["bootstrap_replicate"] for e in seen] == [1, 2, 3]
    assert one["intervals"] == two["intervals"] and one["std"] == two["std"]
    lo, hi = one["intervals"]["gain_v"]
    assert lo <= hi and one["std"]["gain_v"] > 0
    with pytest.raises(ValueError, match="at least 2"):
        parametric_bootstrap(ENS, trials, res, 1, options)
