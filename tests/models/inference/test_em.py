"""Monte Carlo EM: batched runs, the latent noise held fixed."""

import copy
import math

import pytest
import torch

from models.inference import em as em_phase
from models.inference import fit
from models.inference.parameters import Parameters
from models.inference.policy import PolicyModel
from tests.models.inference.common import ENS, SPEC, _quick, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_em_runs_batch_their_m_steps_and_each_moves_as_it_would_alone(monkeypatch):
    """EM splits each M-step into ALONE_CHUNKS chunks of the trials, and runs batched in _em_runs
    (θ and σ_a a row per trial) move each as it would alone with its generator: the gradients are
    the same sums, Adam is elementwise (to rounding), and each stops by its own trace."""
    d = torch.float64  # Adam's first steps go by the gradients' signs: no rounding to tell apart
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    trials = simulate({"gain_v": 2.4}, 12, seed=23).to(dtype=d)
    options = _quick(patience=1, tol=2.0).resolved()  # the first start is calm by its third iteration, the second not
    chunk_counts = []
    real_draw_chunks = em_phase.draw_chunks

    def counted(trials, obs, chunk_rows):
        chunks = real_draw_chunks(trials, obs, chunk_rows)
        chunk_counts.append((trials.n, len(chunks)))
        return chunks

    monkeypatch.setattr(em_phase, "draw_chunks", counted)
    starts = [SPEC.theta_centre(d), SPEC.theta_from_unit(torch.full((SPEC.theta_dim,), 0.5, dtype=d))]

    def params(k: int) -> Parameters:
        return Parameters(SPEC, {}, starts[k], 0.1 if k == 0 else 0.3, d)

    alone = []
    for k in range(2):
        for pieces in (1, em_phase.ALONE_CHUNKS):
            monkeypatch.setattr(em_phase, "ALONE_CHUNKS", pieces)
            chunk_counts.clear()
            p = params(k)
            run = em_phase.em(model, trials, p, options, torch.Generator().manual_seed(8 + k), 4, None, None, None)
            assert chunk_counts == [(12, pieces)] * run.iterations
            alone.append((run, p.theta().detach()))
        (one, one_end), (two, two_end) = alone[-2:]
        assert not torch.allclose(two_end, starts[k])
        assert torch.allclose(two_end, one_end, rtol=1e-9, atol=1e-12)
        assert one.trace[-1]["log_likelihood"] == pytest.approx(two.trace[-1]["log_likelihood"], rel=1e-9)
    batch = [params(0), params(1)]
    chunk_counts.clear()
    runs = em_phase.em_runs(
        model, trials, batch, options, [torch.Generator().manual_seed(8 + k) for k in range(2)], 4, None, None, [0, 1]
    )
    for k, run in enumerate(runs):
        own, own_end = alone[2 * k + 1]
        assert (run.iterations, run.converged) == (own.iterations, own.converged)
        assert [e["start"] for e in run.trace] == [k] * run.iterations
        assert torch.allclose(batch[k].theta().detach(), own_end, rtol=1e-9, atol=1e-12)
        own_ll = [e["log_likelihood"] for e in own.trace]
        assert [e["log_likelihood"] for e in run.trace] == pytest.approx(own_ll, rel=1e-9)
    assert [n for n, _ in chunk_counts] == [24, 24, 24, 12]  # one batch of both runs' trials, then one run's
    assert [(run.iterations, run.converged) for run in runs] == [(3, True), (4, False)]


def test_em_holding_the_noise_fixed_escapes_the_trusted_model_mode():
    """An agent that trusts its observations (low obs_noise_v) and has a high believed gain. With the
    draws o held fixed in the M-step, EM from the prior centre stays near the observation noise it
    drew them at and bends the gain instead; with their standardised noise ε held fixed (the
    default), o moves with θ and EM heads for the truth."""
    true = {"gain_v": 2.6, "obs_noise_v": 0.05}
    trials = simulate(true, 30, seed=14)
    centre = SPEC.theta_dict(SPEC.theta_centre())  # gain_v 2.0, obs_noise_v 0.21
    fixed = {k: v for k, v in centre.items() if k not in true}
    fits = {
        latent: fit(ENS, trials, _quick(fixed=fixed, seed=6, latent=latent, uncertainty=False)).theta
        for latent in ("noise", "observations")
    }
    noise_error = {k: abs(math.log(f["obs_noise_v"] / 0.05)) for k, f in fits.items()}
    gain_error = {k: abs(f["gain_v"] - 2.6) for k, f in fits.items()}
    assert noise_error["noise"] < 0.5 * noise_error["observations"], fits
    assert gain_error["noise"] < 0.8 * gain_error["observations"], fits
