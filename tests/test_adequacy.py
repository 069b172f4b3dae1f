"""The live adequacy test: its vectorised CUSUM against a plain per-sample loop of the
documented recursion, its flag read back from the recorded columns, and what it flags."""
from __future__ import annotations

import math

import numpy as np
import pytest

from app.services.adequacy import LAMBDA, THRESHOLD, Z_CLIP, AdequacyMonitor, flag_of_columns


def loop_reference(t, z, w):
    """The recursion of the module docstring, one sample at a time: (S/THRESHOLD per sample,
    first flagged t, change point t, RMS z from the change point on)."""
    s, out = 0.0, []
    start = first = since = None
    z2, n = 0.0, 0
    gain = 0.5 * (1 - 1 / LAMBDA ** 2)
    for ti, zi, wi in zip(t, z, w):
        step = -wi * math.log(LAMBDA) + gain * min(wi * zi * zi, Z_CLIP ** 2)
        if s == 0.0 and step > 0 and first is None:
            start, z2, n = ti, 0.0, 0
        s = max(0.0, s + step)
        if first is not None or s > 0:
            z2, n = z2 + zi * zi, n + 1
        if s >= THRESHOLD and first is None:
            first, since = ti, start
        out.append(s / THRESHOLD)
    return np.array(out), first, since, math.sqrt(z2 / n) if n else math.nan


@pytest.mark.parametrize("block", [1, 37, 1000])
def test_vectorised_cusum_equals_the_recursion_whatever_the_blocks(block):
    rng = np.random.default_rng(4)
    n = 4000
    t = 0.1 * np.arange(n)
    z = rng.standard_normal(n) * np.where(np.arange(n) > 2500, 2.5, 1.0)
    w = np.where(np.arange(n) % 3 == 0, 1.0, 0.4)
    ref, first, since, sigma = loop_reference(t, z, w)
    mon = AdequacyMonitor()
    stats, misfit = [], []
    for a in range(0, n, block):
        s_, m_ = mon.update(t[a:a + block], z[a:a + block], w[a:a + block])
        stats.append(s_)
        misfit.append(m_)
    got = np.concatenate(stats)
    assert np.max(np.abs(got - ref)) < 1e-12
    assert first is not None and mon.first_flagged == first and mon.since == since
    assert mon.residual_sigma == pytest.approx(sigma, rel=1e-12)
    # the recorded columns give the same flag back
    assert flag_of_columns(t, got, np.concatenate(misfit)) == pytest.approx(
        (since, first, sigma), rel=1e-12)
    summary = mon.summary()
    assert summary["model_adequate"] is False
    assert summary["model_inadequate_first_flagged"] == first
    assert "MODEL INADEQUATE since t = " in mon.message()


def test_no_flag_on_gaussian_residuals_nor_on_one_spike():
    rng = np.random.default_rng(7)
    n = 200_000
    t = 0.01 * np.arange(n)
    z = rng.standard_normal(n)
    z[100_000] = 50.0                       # one outlier: at most 6 of the threshold's 12
    mon = AdequacyMonitor()
    stat, misfit = mon.update(t, z, np.ones(n))
    assert not mon.flagged and stat.max() < 1 and mon.summary()["model_adequate"] is True
    assert flag_of_columns(t, stat, misfit) is None
    assert mon.message() == ""


def test_a_misfit_of_many_sigma_is_flagged_at_once_and_weights_slow_it():
    n = 2000
    t = 0.01 * np.arange(n)
    z = np.where(t >= 5.0, 8.0, 0.0)
    fast = AdequacyMonitor()
    fast.update(t, z, np.ones(n))
    assert fast.since == pytest.approx(5.0) and fast.first_flagged == pytest.approx(5.01)
    assert fast.residual_sigma == pytest.approx(8.0)
    # samples worth 1 % of an independent one each: 12 / (0.444·0.64) ≈ 43 samples
    slow = AdequacyMonitor()
    slow.update(t, z, np.full(n, 0.01))
    assert 5.3 < slow.first_flagged < 5.6
