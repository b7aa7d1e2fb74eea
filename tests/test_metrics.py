"""The paper's metrics: RMSE, Acc (rounded distances equal), AccDev (within one metre), per sequence and mean."""

import math

import numpy as np
import pytest

from distancenet.metrics import distance_metrics, fit_scale, format_table, sequence_metrics


def test_metrics_follow_their_definitions():
    rng = np.random.default_rng(0)
    true = rng.uniform(0, 15, 200)
    est = true + rng.normal(0, 0.8, 200)
    m = distance_metrics(true, est)
    assert m["windows"] == 200
    assert m["rmse"] == pytest.approx(math.sqrt(sum((e - t) ** 2 for t, e in zip(true, est)) / 200))
    rounded = [(math.floor(t + 0.5), math.floor(e + 0.5)) for t, e in zip(true, est)]
    assert m["acc"] == pytest.approx(sum(a == b for a, b in rounded) / 200)
    assert m["acc_dev"] == pytest.approx(sum(abs(a - b) <= 1 for a, b in rounded) / 200)
    assert 0 < m["acc"] < m["acc_dev"] < 1


def test_rounding_to_full_metres():
    # 2.5 rounds up to 3 (not to even 2), so 2.5 vs 3.4 agrees and 2.5 vs 2.4 does not.
    m = distance_metrics([2.5, 2.5, 2.5], [3.4, 2.4, 4.6])
    assert m["acc"] == pytest.approx(1 / 3)
    assert m["acc_dev"] == pytest.approx(2 / 3)


def test_missing_windows_are_left_out():
    m = distance_metrics([1.0, np.nan, 3.0, 4.0], [1.0, 2.0, np.inf, 5.0])
    assert m["windows"] == 2 and m["rmse"] == pytest.approx(math.sqrt(0.5))
    empty = distance_metrics([np.nan], [1.0])
    assert empty["windows"] == 0 and math.isnan(empty["rmse"])
    with pytest.raises(ValueError, match="same length, got 2 and 3"):
        distance_metrics([1, 2], [1, 2, 3])


def test_sequence_metrics_mean_and_pooled():
    sequences = ["09"] * 3 + ["10"] * 1
    true = np.array([1.0, 2.0, 3.0, 4.0])
    est = np.array([1.0, 2.0, 3.0, 6.0])
    m = sequence_metrics(sequences, true, est)
    assert list(m) == ["09", "10", "mean", "all"]
    assert m["09"]["rmse"] == 0.0 and m["10"]["rmse"] == pytest.approx(2.0)
    assert m["mean"]["rmse"] == pytest.approx(1.0)  # the average over sequences, not over windows
    assert m["all"]["rmse"] == pytest.approx(1.0)    # sqrt(4 / 4)
    assert m["mean"]["acc"] == pytest.approx(0.5) and m["all"]["acc"] == pytest.approx(0.75)
    assert m["mean"]["windows"] == 4
    table = format_table(m)
    assert "09" in table and "mean" in table and "RMSE" in table


def test_fit_scale_recovers_a_known_scale():
    true = np.linspace(0.5, 12, 50)
    assert fit_scale(true, true / 37.0) == pytest.approx(37.0)
    with pytest.raises(ValueError, match="does not move"):
        fit_scale(true, np.zeros(50))
