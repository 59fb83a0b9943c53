"""Gain-schedule fit (tuning.schedule): exact recovery, shape constraints, round trip, bad input."""

import json

import numpy as np
import pytest

from ipmc_opt import InputError
from tuning.schedule import GainSchedule, fit_gain_schedule


def test_recovers_an_exact_monotone_quadratic():
    a = np.array([0.1, 0.2, 0.35, 0.5, 0.6])
    s = (a - 0.1) / 0.5
    K = np.column_stack([2 + 0.5 * s + 0.3 * s**2, 10 - 3 * s + 0.5 * s**2])
    sch = fit_gain_schedule(a, K, names=["kp", "ki"], degree=2, smoothness=0.0)
    assert sch.monotonic == ("increasing", "decreasing")
    np.testing.assert_allclose(sch.coefficients, [[2, 0.5, 0.3], [10, -3, 0.5]], atol=1e-6)
    np.testing.assert_allclose(sch(0.42), [2 + 0.5 * 0.64 + 0.3 * 0.64**2, 10 - 3 * 0.64 + 0.5 * 0.64**2], atol=1e-6)
    assert np.all(sch.residual_rms < 1e-6)


def test_monotone_and_positive_on_the_whole_range():
    rng = np.random.default_rng(1)
    a = np.linspace(0, 1, 7)
    k = 1 + a + 0.3 * rng.standard_normal(7)  # noisy, not monotone as data
    k[3] = -0.5                                # one point below zero
    sch = fit_gain_schedule(a, k, degree=3, monotonic="increasing", lower=0.1)
    grid = np.linspace(0, 1, 201)
    vals = sch(grid)[:, 0]
    assert np.all(np.diff(vals) >= -1e-7)
    assert vals.min() >= 0.1 - 1e-7


def test_clamps_outside_the_tuned_range():
    sch = fit_gain_schedule([1.0, 2.0, 3.0], [[1.0], [2.0], [4.0]])
    np.testing.assert_allclose(sch(0.0), sch(1.0))
    np.testing.assert_allclose(sch(10.0), sch(3.0))


def test_json_round_trip():
    sch = fit_gain_schedule([0.1, 0.3, 0.5], [[1, 5], [1.2, 5.5], [1.5, 5.7]], names=["kp", "ki"], unit="rad")
    back = GainSchedule.from_dict(json.loads(sch.to_json()))
    np.testing.assert_allclose(back(np.linspace(0, 0.6, 9)), sch(np.linspace(0, 0.6, 9)))
    assert back.names == ("kp", "ki") and back.unit == "rad"
    assert "GainSchedule" in str(sch)
    with pytest.raises(InputError):
        GainSchedule.from_dict({"names": ["kp"]})


@pytest.mark.parametrize("amps, gains, kw, match", [
    ([0.1, 0.2], [[1.0], [2.0], [3.0]], {}, "one row per amplitude"),
    ([0.2, 0.2], [[1.0], [2.0]], {}, "at least 2 distinct"),
    ([0.1, 0.2], [[1.0], [np.nan]], {}, "finite"),
    ([0.1, 0.2], [[1.0], [2.0]], {"monotonic": "sideways"}, "monotonic"),
    ([0.1, 0.2], [[1.0], [2.0]], {"degree": -1}, "degree"),
    ([0.1, 0.2], [[1.0], [2.0]], {"names": ["a", "b"]}, "names"),
])
def test_bad_input(amps, gains, kw, match):
    with pytest.raises(InputError, match=match):
        fit_gain_schedule(amps, gains, **kw)
