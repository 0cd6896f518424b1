"""Filters and outlier replacement against their analytic responses."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from tofmap.nav.filters import iir_alpha, iir_highpass, iir_lowpass, moving_average
from tofmap.nav.outliers import neighbour_mean, replace_outliers, thresholds
from tofmap.units import STANDARD_GRAVITY

FS = 200.0


def test_alpha_from_cutoff():
    assert iir_alpha(1.0, FS) == pytest.approx(math.exp(-2 * math.pi / FS))
    with pytest.raises(ValueError, match="Nyquist"):
        iir_alpha(150.0, FS)


def test_iir_step_response_is_one_minus_alpha_power():
    alpha = iir_alpha(2.0, FS)
    x = np.r_[np.zeros(10), np.ones(300)]
    y = iir_lowpass(x, 2.0, FS, zero_phase=False)
    j = np.arange(300)
    np.testing.assert_allclose(y[:10], 0.0, atol=1e-15)
    np.testing.assert_allclose(y[10:], 1.0 - alpha ** (j + 1), atol=1e-12)


def test_iir_starts_from_first_sample_without_transient():
    y = iir_lowpass(np.full(50, 7.0), 1.0, FS, zero_phase=False)
    np.testing.assert_allclose(y, 7.0)


@pytest.mark.parametrize("f", [0.5, 2.0, 5.0, 20.0])
def test_iir_frequency_response(f):
    fc = 2.0
    alpha = iir_alpha(fc, FS)
    w = 2 * math.pi * f / FS
    h = (1 - alpha) / (1 - alpha * np.exp(-1j * w))  # H(e^jw) of the single pole
    t = np.arange(int(40 * FS)) / FS
    x = np.sin(2 * math.pi * f * t)
    steady = slice(len(t) // 2, len(t) - len(t) // 8)
    ref = np.sin(2 * math.pi * f * t[steady] + np.angle(h)) * abs(h)
    y = iir_lowpass(x, fc, FS, zero_phase=False)
    np.testing.assert_allclose(y[steady], ref, atol=2e-3 * max(abs(h), 0.05))
    # zero-phase: squared magnitude and no phase shift
    yz = iir_lowpass(x, fc, FS, zero_phase=True)
    np.testing.assert_allclose(yz[steady], abs(h) ** 2 * x[steady], atol=2e-3)


def test_highpass_is_the_complement():
    x = np.random.default_rng(0).normal(size=500)
    np.testing.assert_allclose(iir_highpass(x, 1.0, FS) + iir_lowpass(x, 1.0, FS), x, atol=1e-12)
    # a constant (bias) is removed entirely
    np.testing.assert_allclose(iir_highpass(np.full(400, 3.0), 1.0, FS, zero_phase=False), 0.0, atol=1e-12)


def test_moving_average_window():
    m = 7
    impulse = np.zeros(30)
    impulse[5] = 1.0
    y = moving_average(impulse, m, zero_phase=False)
    np.testing.assert_allclose(y[5:5 + m], 1.0 / m)
    assert np.abs(np.delete(y, np.arange(5, 5 + m))).max() < 1e-15
    step = moving_average(np.r_[np.zeros(10), np.ones(20)], m, zero_phase=False)
    np.testing.assert_allclose(step[10:10 + m], (np.arange(m) + 1) / m)
    np.testing.assert_allclose(step[10 + m - 1:], 1.0)
    # zero-phase: symmetric (triangular, 2m − 1 taps) around the impulse, unit gain
    yz = moving_average(np.r_[np.zeros(30), 1.0, np.zeros(30)], m, zero_phase=True)
    np.testing.assert_allclose(yz[30 - (m - 1):30 + m], np.convolve(np.full(m, 1 / m), np.full(m, 1 / m)), atol=1e-12)
    assert yz.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        moving_average(impulse, 0)


def test_filters_work_on_columns():
    x = np.random.default_rng(1).normal(size=(300, 3))
    y = iir_lowpass(x, 3.0, FS)
    for k in range(3):
        np.testing.assert_allclose(y[:, k], iir_lowpass(x[:, k], 3.0, FS))


def test_thresholds_are_the_studys():
    th = thresholds()
    assert np.degrees(th["roll"][1]) == pytest.approx(37.5)
    assert th["ax"][1] / STANDARD_GRAVITY == pytest.approx(0.3125)
    assert th["az"][0] / STANDARD_GRAVITY == pytest.approx(0.6875)
    assert th["az"][1] / STANDARD_GRAVITY == pytest.approx(1.3125)
    assert np.degrees(th["gz"][1]) == pytest.approx(125.0)
    assert "yaw" not in th


def test_outliers_replaced_by_neighbour_mean():
    rng = np.random.default_rng(2)
    n = 1000
    table = pd.DataFrame({"t": np.arange(n) / FS, "ax": rng.normal(0, 0.1, n), "yaw": np.full(n, 3.0),
                          "az": np.full(n, STANDARD_GRAVITY)})
    spikes = [100, 500, 501, 900]
    table.loc[spikes, "ax"] = 5.0  # > 0.3125 g
    table.loc[[300], "az"] = np.nan
    table.loc[[10], "yaw"] = 100.0  # yaw is exempt
    fixed, counts = replace_outliers(table, window=100)
    assert counts["ax"] == {"outliers": 4, "nan": 0, "unrepaired": 0}
    assert counts["az"] == {"outliers": 0, "nan": 1, "unrepaired": 0}
    ax = table["ax"].to_numpy()
    good = np.ones(n, bool)
    good[spikes] = False
    for k in spikes:
        window = [j for j in range(k - 50, k + 51) if j != k and 0 <= j < n and good[j]]
        assert fixed["ax"].iloc[k] == pytest.approx(ax[window].mean())
    assert fixed["az"].iloc[300] == pytest.approx(STANDARD_GRAVITY)
    assert fixed["yaw"].iloc[10] == 100.0
    untouched = np.setdiff1d(np.arange(n), spikes)
    np.testing.assert_array_equal(fixed["ax"].to_numpy()[untouched], ax[untouched])
    assert table["ax"].iloc[100] == 5.0  # the input table is not modified


def test_neighbour_mean_without_good_neighbours_is_nan():
    v = np.array([1.0, 2.0, 3.0])
    assert np.isnan(neighbour_mean(v, np.array([True, True, True]), 10)).all()
