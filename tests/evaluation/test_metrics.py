"""Tests of the continual-learning metrics on hand-computed tiny performance matrices."""

import numpy as np
import pytest
import torch

from torchrl_options.evaluation import (
    area_under_curve,
    average_performance,
    backward_transfer,
    continual_metrics,
    dm_control_return_range,
    forgetting,
    forward_transfer,
    normalize_returns,
    performance_matrix,
)

# R[i, j]: return on task j after training on task i (upper triangle: not seen yet).
R = np.array([[0.8, np.nan, np.nan], [0.6, 0.9, np.nan], [0.2, 0.9, 0.7]])


def test_average_performance_is_the_mean_of_the_final_row():
    assert average_performance(R) == pytest.approx((0.2 + 0.9 + 0.7) / 3)
    assert average_performance(torch.tensor([[0.5]])) == 0.5


def test_average_performance_rejects_an_incomplete_final_row():
    with pytest.raises(ValueError, match="final row"):
        average_performance([[0.5, np.nan]])


def test_forgetting_is_continual_worlds_own_end_minus_final_over_all_tasks():
    # task 0: 0.8 - 0.2 = 0.6; task 1: 0.9 - 0.9 = 0; task 2 (last): 0, still in the mean.
    np.testing.assert_allclose(forgetting(R, per_task=True), [0.6, 0.0, 0.0])
    assert forgetting(R) == pytest.approx(0.6 / 3)
    assert forgetting([[0.4]]) == 0.0


def test_forgetting_and_backward_transfer_on_a_2x2_matrix_by_hand():
    R2 = [[0.8, 0.1], [0.5, 0.9]]
    # Continual World: ((0.8 - 0.5) + 0) / 2 tasks; GEM: (0.5 - 0.8) / (2 - 1) tasks.
    assert forgetting(R2) == pytest.approx(0.15)
    assert backward_transfer(R2) == pytest.approx(-0.3)
    np.testing.assert_allclose(forgetting(R2, per_task=True), [0.3, 0.0])
    np.testing.assert_allclose(backward_transfer(R2, per_task=True), [-0.3])


def test_backward_transfer_is_gems_final_minus_own_end_over_the_first_tasks():
    # task 0: 0.2 - 0.8 = -0.6; task 1: 0.9 - 0.9 = 0; the last task is left out.
    np.testing.assert_allclose(backward_transfer(R, per_task=True), [-0.6, 0.0])
    assert backward_transfer(R) == pytest.approx(-0.3)
    # BWT = -F N / (N - 1): the two differ in sign and normaliser only
    assert backward_transfer(R) == pytest.approx(-forgetting(R) * 3 / 2)


def test_backward_transfer_of_a_single_task_is_undefined():
    assert np.isnan(backward_transfer([[0.4]]))
    assert backward_transfer([[0.4]], per_task=True).shape == (0,)


def test_negative_forgetting_when_a_task_improves_later():
    assert forgetting([[0.2, 0.0], [0.5, 0.9]]) == pytest.approx(-0.15)
    assert backward_transfer([[0.2, 0.0], [0.5, 0.9]]) == pytest.approx(0.3)


def test_forgetting_needs_a_square_matrix():
    with pytest.raises(ValueError, match="square"):
        forgetting(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="square"):
        backward_transfer(np.zeros((2, 3)))


def test_area_under_curve_by_hand():
    assert area_under_curve([0.0, 1.0]) == pytest.approx(0.5)
    assert area_under_curve([0.2, 0.2, 0.2]) == pytest.approx(0.2)
    # trapezoids 0.5 * 1 + 1.0 * 2 over length 3
    assert area_under_curve([0.0, 1.0, 1.0], steps=[0, 1, 3]) == pytest.approx(2.5 / 3)
    assert area_under_curve([0.7]) == 0.7
    with pytest.raises(ValueError, match="strictly increasing"):
        area_under_curve([0.0, 1.0], steps=[1, 1])


def test_forward_transfer_continual_world_normalised_form_by_hand():
    curves = [[0.5, 1.0], [0.0, 0.0]]
    references = [[0.0, 1.0], [0.0, 0.5]]
    # task 0: (0.75 - 0.5) / (1 - 0.5) = 0.5; task 1: (0 - 0.25) / 0.75 = -1/3
    np.testing.assert_allclose(forward_transfer(curves, references, per_task=True), [0.5, -1 / 3])
    assert forward_transfer(curves, references) == pytest.approx((0.5 - 1 / 3) / 2)


def test_forward_transfer_is_undefined_when_the_reference_is_perfect():
    values = forward_transfer([[1.0], [0.5, 1.0]], [[1.0], [0.0, 1.0]], per_task=True)
    assert np.isnan(values[0]) and values[1] == pytest.approx(0.5)
    assert forward_transfer([[1.0], [0.5, 1.0]], [[1.0], [0.0, 1.0]]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="equally long"):
        forward_transfer([[0.1]], [])


def test_normalize_returns_by_the_dm_control_range():
    low, high = dm_control_return_range(500, frame_skip=2)
    assert (low, high) == (0.0, 1000.0)
    np.testing.assert_allclose(normalize_returns([[250.0, 1000.0]], low, high), [[0.25, 1.0]])
    per_task = normalize_returns([[1.0, 3.0]], [0.0, 1.0], [2.0, 5.0])
    np.testing.assert_allclose(per_task, [[0.5, 0.5]])
    with pytest.raises(ValueError, match="high must be > low"):
        normalize_returns([1.0], 1.0, 1.0)
    with pytest.raises(ValueError, match="episode_steps"):
        dm_control_return_range(0)


def test_performance_matrix_from_per_stage_evaluations():
    matrix = performance_matrix([{"a": 1.0}, {"a": 0.5, "b": 2.0}], ["a", "b"])
    np.testing.assert_array_equal(matrix, [[1.0, np.nan], [0.5, 2.0]])
    with pytest.raises(ValueError, match="unknown tasks"):
        performance_matrix([{"c": 1.0}], ["a", "b"])


def test_continual_metrics_summary():
    out = continual_metrics(R, [[0.5, 1.0]] * 3, [[0.0, 1.0]] * 3)
    assert out == pytest.approx(
        {
            "average_performance": 1.8 / 3,
            "forgetting": 0.2,
            "backward_transfer": -0.3,
            "forward_transfer": 0.5,
        }
    )
    assert set(continual_metrics(R)) == {"average_performance", "forgetting", "backward_transfer"}
    single = continual_metrics([[0.4]])
    assert single["forgetting"] == 0.0 and np.isnan(single["backward_transfer"])


SQUARE_METRICS = [forgetting, backward_transfer, continual_metrics]


@pytest.mark.parametrize("metric", SQUARE_METRICS, ids=lambda f: f.__name__)
@pytest.mark.parametrize(
    "matrix, match",
    [
        (
            [[0.8, 0.1], [0.5]],
            r"R must be a square \[N, N\] matrix .*ragged rows of lengths \[2, 1\]",
        ),
        ([[0.8, "x"], [0.5, 0.9]], r"R must be a square \[N, N\] matrix .*could not convert"),
        ([[np.inf, 0.1], [0.5, 0.9]], r"R must be finite .*got inf at \[\(0, 0\)\]"),
        ([[0.8, -np.inf], [0.5, 0.9]], r"R must be finite .*got inf at \[\(0, 1\)\]"),
        ([[np.nan, 0.1], [0.5, 0.9]], r"R must be finite on the diagonal .*NaN at \[\(0, 0\)\]"),
        ([[0.8, 0.1], [np.nan, 0.9]], r"R must be finite on the diagonal .*NaN at \[\(1, 0\)\]"),
    ],
    ids=["ragged", "non-number", "inf-diagonal", "inf-unread", "nan-diagonal", "nan-last-row"],
)
def test_ragged_or_non_finite_R_is_refused(metric, matrix, match):
    with pytest.raises(ValueError, match=match):
        metric(matrix)


def test_nan_placeholders_outside_the_read_entries_are_accepted():
    # the upper triangle of R (tasks not evaluated yet) is what performance_matrix leaves NaN
    assert forgetting(R) == pytest.approx(0.2) and backward_transfer(R) == pytest.approx(-0.3)


def test_average_performance_refuses_ragged_and_infinite_R():
    with pytest.raises(ValueError, match=r"R must be a non-empty \[stages, tasks\] .*ragged"):
        average_performance([[0.1, 0.2], [0.3]])
    with pytest.raises(ValueError, match=r"R must be finite .*inf at \[\(1, 1\)\]"):
        average_performance([[0.1, 0.2], [0.3, np.inf]])


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda: area_under_curve([0.1, np.nan]),
            r"values must be finite, got NaN/inf at \[\(1,\)\]",
        ),
        (lambda: area_under_curve([0.1, 0.2], steps=[0, np.inf]), "steps must be finite"),
        (lambda: area_under_curve([[0.1, 0.2], [0.3]]), "values must be a 1-D curve .*ragged"),
        (
            lambda: forward_transfer([[0.1, np.inf]], [[0.0, 1.0]]),
            r"curves\[0\] must be finite",
        ),
        (
            lambda: forward_transfer([[0.1, 0.2]], [[0.0, np.nan]]),
            r"reference_curves\[0\] must be finite",
        ),
        (lambda: normalize_returns([[np.inf]], 0.0, 1.0), "returns must be finite"),
        (lambda: normalize_returns([[1.0]], 0.0, np.inf), "low and high must be finite"),
    ],
    ids=["auc-nan", "auc-steps-inf", "auc-ragged", "ft-curve", "ft-reference", "returns", "high"],
)
def test_curves_and_returns_must_be_finite(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_normalize_returns_keeps_the_nan_placeholders():
    out = normalize_returns([[500.0, np.nan]], 0.0, 1000.0)
    assert out[0, 0] == 0.5 and np.isnan(out[0, 1])
