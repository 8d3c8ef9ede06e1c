"""Aggregation over seeds (rlhf.aggregate): the t-interval's known answers, curves, the methods table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rlhf.aggregate import SeedBand, aggregate_methods, curve_band, seed_band


def test_seed_band_known_answers() -> None:
    # 1, 2, 3: mean 2, s = 1, t(0.975, 2) = 4.3027 (printed tables) → half-width 4.3027 / √3 = 2.4841.
    band = seed_band([1.0, 2.0, 3.0])
    assert band.mean == 2.0 and band.n == 3
    assert band.high - band.mean == pytest.approx(4.3027 / math.sqrt(3), abs=1e-4)
    assert band.mean - band.low == pytest.approx(band.high - band.mean)
    # 0, 1: s = 1/√2, t(0.975, 1) = 12.706 → half-width 12.706 · (1/√2) / √2 = 6.353.
    two = seed_band([0.0, 1.0])
    assert (two.low, two.high) == pytest.approx((0.5 - 6.3531, 0.5 + 6.3531), abs=1e-3)
    # 90 % with n = 5: t(0.95, 4) = 2.1318.
    five = seed_band([2.0, 4.0, 4.0, 4.0, 6.0], confidence=0.9)
    assert five.high - 4.0 == pytest.approx(2.1318 * math.sqrt(2.0) / math.sqrt(5), abs=1e-4)
    # One value or equal values: no spread, a zero-width band.
    assert seed_band([0.7]) == SeedBand(0.7, 0.7, 0.7, 1)
    assert seed_band([0.7, 0.7, 0.7]) == SeedBand(0.7, 0.7, 0.7, 3)


@given(st.lists(st.floats(-100, 100), min_size=2, max_size=8), st.floats(0.5, 0.99))
def test_seed_band_contains_the_mean_and_widens_with_confidence(values: list[float], c: float) -> None:
    band, wider = seed_band(values, c), seed_band(values, min(c + 0.005, 0.995))
    assert band.low <= band.mean <= band.high
    assert wider.low <= band.low + 1e-9 and wider.high >= band.high - 1e-9


@pytest.mark.parametrize(
    "values, match", [([], "non-empty"), ([[1.0]], "non-empty"), ([1.0, math.nan], "finite")]
)
def test_seed_band_errors(values: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        seed_band(values)
    with pytest.raises(ValueError, match="confidence"):
        seed_band([1.0, 2.0], confidence=1.0)


def test_curve_band_clips_then_averages_point_by_point() -> None:
    steps = [0, 10, 20]
    x, mean, low, high = curve_band([steps, steps], [[0.0, -30.0, 1.0], [0.0, 1.0, 1.0]])
    np.testing.assert_array_equal(x, steps)
    # −30 counts as −1 (clipped), so the middle mean is 0, not −14.5.
    np.testing.assert_allclose(mean, [0.0, 0.0, 1.0])
    half = 12.7062 * math.sqrt(2.0) / math.sqrt(2)  # s of (−1, 1) is √2
    np.testing.assert_allclose(high - mean, [0.0, half, 0.0], atol=1e-3)
    np.testing.assert_allclose(mean - low, high - mean)
    _, raw, _, _ = curve_band([steps, steps], [[0.0, -30.0, 1.0], [0.0, 1.0, 1.0]], clip=None)
    assert raw[1] == -14.5
    with pytest.raises(ValueError, match="other steps"):
        curve_band([steps, [0, 10, 30]], [[0, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="one steps array per curve"):
        curve_band([], [])


def _method(scaled: float, aac: float | None, curve: list[float] | None = None) -> dict:
    m = {
        "scaled_return": scaled,
        "average_return": 10 * scaled,
        "env_steps": 0 if curve is None else 20,
        "aac": aac,
    }
    if curve is not None:
        m["curve"] = {"steps": [0, 10, 20], "scaled_return": curve}
        m["best_scaled_return"] = max(curve)
    return m


def test_aggregate_methods_keeps_the_single_seed_keys_as_means() -> None:
    runs = [
        {"greedy": _method(1.0, None), "q": _method(0.5, 0.8, [0.0, 0.2, 0.5])},
        {"greedy": _method(0.0, None), "q": _method(1.0, 0.4, [0.0, 0.6, 1.0])},
    ]
    table = aggregate_methods(runs)
    assert list(table) == ["greedy", "q"]
    g, q = table["greedy"], table["q"]
    assert g["scaled_return"] == 0.5 and g["aac"] is None and g["aac_band"] is None and "curve" not in g
    assert g["average_return"] == 5.0 and g["env_steps"] == 0
    assert g["scaled_return_band"] == pytest.approx([0.5 - 6.3531, 0.5 + 6.3531], abs=1e-3)
    assert q["aac"] == pytest.approx(0.6) and q["per_seed"] == {
        "scaled_return": [0.5, 1.0],
        "aac": [0.8, 0.4],
    }
    assert q["curve"]["steps"] == [0, 10, 20]
    np.testing.assert_allclose(q["curve"]["scaled_return"], [0.0, 0.4, 0.75])
    assert q["curve"]["low"][0] == q["curve"]["high"][0] == 0.0
    assert q["best_scaled_return"] == 0.75
    with pytest.raises(ValueError, match="differ"):
        aggregate_methods([{"a": _method(1.0, None)}, {"b": _method(1.0, None)}])
    with pytest.raises(ValueError, match="env_steps"):
        aggregate_methods(
            [{"q": _method(1.0, 0.1, [0, 0, 0])}, {"q": {**_method(1.0, 0.1, [0, 0, 0]), "env_steps": 7}}]
        )
