"""Metrics of the success matrix R[t, j] against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mope import metrics

# After task 0, 1, 2 (rows) on scenarios intersection, circular, roundabout, urban (columns).
R = np.array(
    [
        [0.90, 0.10, 0.00, 0.20],
        [0.60, 0.80, 0.20, 0.30],
        [0.50, 0.70, 0.90, 0.40],
    ]
)


def test_final_success_averages_the_task_scenarios_of_the_last_row():
    assert metrics.final_success(R) == pytest.approx((0.5 + 0.7 + 0.9) / 3)


def test_forgetting_is_own_end_of_training_minus_final():
    np.testing.assert_allclose(metrics.forgetting_per_task(R), [0.9 - 0.5, 0.8 - 0.7])
    assert metrics.forgetting(R) == pytest.approx(0.25)
    assert metrics.backward_transfer(R) == pytest.approx(-0.25)


def test_forgetting_is_the_drop_from_the_best_earlier_row_chaudhry():
    """Task 0 improves after its own training (0.5 → 0.9) and ends at 0.6: forgetting counts the
    drop from the best row (0.3), BWT compares with the end of its own training (+0.1)."""
    R2 = np.array([[0.5, 0.0, 0.0], [0.9, 0.7, 0.0], [0.6, 0.7, 0.8]])
    np.testing.assert_allclose(metrics.forgetting_per_task(R2), [0.9 - 0.6, 0.7 - 0.7])
    assert metrics.forgetting(R2) == pytest.approx(0.15)
    assert metrics.backward_transfer(R2) == pytest.approx(((0.6 - 0.5) + 0.0) / 2)


def test_no_forgetting_and_improvement():
    perfect = np.array([[1.0, 0.0], [1.0, 1.0]])
    assert metrics.forgetting(perfect) == 0.0
    improving = np.array([[0.5, 0.0], [0.8, 0.9]])
    assert metrics.backward_transfer(improving) == pytest.approx(0.3)
    assert math.isnan(metrics.forgetting(np.array([[0.7]])))


def test_forward_transfer_gem_uses_success_before_training():
    # (R[0,1] - b_1 + R[1,2] - b_2) / 2
    assert metrics.forward_transfer_gem(R, [0.0, 0.05, 0.1]) == pytest.approx(((0.1 - 0.05) + (0.2 - 0.1)) / 2)
    with pytest.raises(ValueError, match="baseline"):
        metrics.forward_transfer_gem(R, [0.0])


def test_continual_world_forward_transfer():
    assert metrics.auc([0.0, 0.5, 1.0]) == pytest.approx(0.5)
    assert metrics.auc([0.2, 0.2, 0.2, 0.2]) == pytest.approx(0.2)
    assert metrics.auc([0.7]) == 0.7
    ft = metrics.forward_transfer_per_task([0.6, 0.3, 0.9], [0.2, 0.5, 1.0])
    np.testing.assert_allclose(ft[:2], [(0.6 - 0.2) / 0.8, (0.3 - 0.5) / 0.5])
    assert math.isnan(ft[2])  # the reference had nothing left to learn
    assert metrics.forward_transfer([0.6, 0.3, 0.9], [0.2, 0.5, 1.0]) == pytest.approx((0.5 - 0.4) / 2)


def test_matrix_shape_is_checked():
    with pytest.raises(ValueError, match="success matrix"):
        metrics.forgetting(np.zeros((3, 2)))


def test_summary_names():
    assert set(metrics.summary(R)) == {"cl/final_success", "cl/forgetting", "cl/backward_transfer"}


def test_t_confidence_interval_by_hand():
    mean, low, high = metrics.t_confidence_interval([0.5, 0.6, 0.7])
    half = 4.302652729911275 * 0.1 / math.sqrt(3)  # t_{0.975, 2} · s / √n
    assert mean == pytest.approx(0.6)
    assert (low, high) == (pytest.approx(0.6 - half), pytest.approx(0.6 + half))
    # Per scenario over seeds (axis 0), and one seed gives no interval.
    m, lo, hi = metrics.t_confidence_interval(np.stack([R, R + 0.1]), axis=0)
    assert m.shape == R.shape and np.all(lo < m) and np.all(m < hi)
    _, lo1, _ = metrics.t_confidence_interval([0.4])
    assert np.isnan(lo1)


def test_bootstrap_confidence_interval():
    values = np.array([0.2, 0.4, 0.5, 0.6, 0.9])
    point, low, high = metrics.bootstrap_confidence_interval(values, n_resamples=2000)
    assert point == pytest.approx(values.mean())
    assert values.min() <= low < point < high <= values.max()
    assert metrics.bootstrap_confidence_interval(values, n_resamples=2000) == (point, low, high)  # seeded
    wide = metrics.bootstrap_confidence_interval(values, confidence=0.99, n_resamples=2000)
    assert wide[1] <= low and wide[2] >= high
    assert metrics.bootstrap_confidence_interval([0.3, 0.3]) == (0.3, 0.3, 0.3)


def test_cl_metrics_of_a_hand_matrix():
    R = np.array([[0.9, 0.1, 0.0], [0.7, 0.8, 0.2], [0.5, 0.6, 0.9]])
    m = metrics.cl_metrics(R, ["a", "b", "c"], ["a", "b", "c"], np.array([0.0, 0.1, 0.1]))
    assert m["cl/final_success"] == pytest.approx((0.5 + 0.6 + 0.9) / 3)
    assert m["cl/forgetting"] == pytest.approx(((0.9 - 0.5) + (0.8 - 0.6)) / 2)
    assert m["cl/bwt"] == pytest.approx(-m["cl/forgetting"])
    assert m["cl/fwt"] == pytest.approx(((0.1 - 0.1) + (0.2 - 0.1)) / 2)
    text = metrics.format_matrix(["a", "b", "c"], ["a", "b", "c"], R)
    assert "0: a" in text and "0.900" in text
    csv = metrics.matrix_csv(["a", "b", "c"], ["a", "b", "c"], np.array([[0.9, np.nan, 0.0]]))
    assert csv.splitlines() == ["after_task,a,b,c", "a,0.9000,,0.0000"]


def test_cl_metrics_of_a_stream_still_running():
    """Unfinished rows are nan: no final success yet, the rest over the finished tasks."""
    R = np.array([[0.9, 0.1, 0.0], [0.7, 0.8, 0.2], [np.nan] * 3])
    m = metrics.cl_metrics(R, ["a", "b", "c"], ["a", "b", "c"], None)
    assert m["cl/final_success"] is None and "cl/fwt" not in m
    assert m["cl/avg_success"] == pytest.approx((0.7 + 0.8 + 0.2) / 3)
    assert m["cl/forgetting"] == pytest.approx(0.9 - 0.7)
    assert metrics.cl_metrics(np.full((2, 2), np.nan), ["a", "b"], ["a", "b"], None) == {}
