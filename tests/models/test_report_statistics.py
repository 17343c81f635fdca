"""The report's statistics (models/report/common.py) against a reference implementation."""

import numpy as np
import pytest


def test_ks_statistic_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    from models.report import ks_2samp

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=40), rng.normal(0.4, 1.2, size=300)
    ours = ks_2samp(a, b)
    ref = scipy_stats.ks_2samp(a, b, method="asymp")
    assert ours[0] == pytest.approx(ref.statistic) and ours[1] == pytest.approx(ref.pvalue, abs=0.02)
