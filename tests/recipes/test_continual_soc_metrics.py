"""The recipe's metrics in results.json and the printed summary table: forgetting (Continual
World) and backward transfer (GEM), each named for its definition. No training: hand-made R."""

from __future__ import annotations

import json

import numpy as np
import pytest


def _results(io, evaluations, tasks):
    return io.continual_results(
        evaluations,
        tasks,
        curves={t: [] for t in tasks},
        initial=None,
        frames_per_task=10,
        episode_steps=10,
        frame_skip=1,  # return range [0, 10]: R below is normalised by 10
    )


def test_results_report_continual_world_forgetting_and_gem_backward_transfer(io, utils):
    tasks = ["a", "b"]
    # normalised R = [[0.8, 0.1], [0.5, 0.9]]
    results = _results(io, [{"a": 8.0, "b": 1.0}, {"a": 5.0, "b": 9.0}], tasks)
    metrics = results["metrics"]
    assert metrics["forgetting"] == pytest.approx(0.15)  # ((0.8 - 0.5) + 0) / 2
    assert metrics["backward_transfer"] == pytest.approx(-0.3)  # (0.5 - 0.8) / 1
    assert json.loads(json.dumps(results))["metrics"] == metrics  # what results.json holds
    table = utils.summary_table(tasks, np.asarray(results["R_raw"]), metrics)
    rows = {line.split()[0]: line.split()[1] for line in table.splitlines()[4:] if line}
    assert rows["forgetting"] == "0.150" and rows["backward_transfer"] == "-0.300"


def test_one_task_has_zero_forgetting_and_no_backward_transfer(io, utils):
    results = _results(io, [{"a": 4.0}], ["a"])
    metrics = results["metrics"]
    assert metrics["forgetting"] == 0.0 and metrics["backward_transfer"] is None
    json.dumps(results, allow_nan=False)  # strict JSON: no NaN
    table = utils.summary_table(["a"], np.asarray(results["R_raw"]), metrics)
    assert "backward_transfer           n/a" in table
