"""The continual metrics of a run's results.json: forgetting (Continual World) and backward
transfer (GEM), each named for its definition. No training: hand-made R."""

from __future__ import annotations

import json

import pytest

from torchrl_options.evaluation import continual_results


def hand_made_results(evaluations, tasks):
    """``continual_results`` of hand-made evaluations, no curves (also used by the recipe's
    summary-table test)."""
    return continual_results(
        evaluations,
        tasks,
        curves={t: [] for t in tasks},
        initial=None,
        frames_per_task=10,
        episode_steps=10,
        frame_skip=1,  # return range [0, 10]: R below is normalised by 10
    )


def test_results_report_continual_world_forgetting_and_gem_backward_transfer():
    tasks = ["a", "b"]
    # normalised R = [[0.8, 0.1], [0.5, 0.9]]
    results = hand_made_results([{"a": 8.0, "b": 1.0}, {"a": 5.0, "b": 9.0}], tasks)
    metrics = results["metrics"]
    assert metrics["forgetting"] == pytest.approx(0.15)  # ((0.8 - 0.5) + 0) / 2
    assert metrics["backward_transfer"] == pytest.approx(-0.3)  # (0.5 - 0.8) / 1
    assert json.loads(json.dumps(results))["metrics"] == metrics  # what results.json holds


def test_one_task_has_zero_forgetting_and_no_backward_transfer():
    results = hand_made_results([{"a": 4.0}], ["a"])
    metrics = results["metrics"]
    assert metrics["forgetting"] == 0.0 and metrics["backward_transfer"] is None
    json.dumps(results, allow_nan=False)  # strict JSON: no NaN
