"""The recipe's printed summary table of the continual metrics in results.json (computed by
:func:`torchrl_options.evaluation.continual_results`, tested in tests/evaluation). No training:
hand-made R."""

from __future__ import annotations

import numpy as np

from tests.evaluation.test_results import hand_made_results


def test_summary_table_prints_continual_world_forgetting_and_gem_backward_transfer(utils):
    tasks = ["a", "b"]
    # normalised R = [[0.8, 0.1], [0.5, 0.9]]
    results = hand_made_results([{"a": 8.0, "b": 1.0}, {"a": 5.0, "b": 9.0}], tasks)
    table = utils.summary_table(tasks, np.asarray(results["R_raw"]), results["metrics"])
    rows = {line.split()[0]: line.split()[1] for line in table.splitlines()[4:] if line}
    assert rows["forgetting"] == "0.150" and rows["backward_transfer"] == "-0.300"


def test_summary_table_of_one_task_has_no_backward_transfer(utils):
    results = hand_made_results([{"a": 4.0}], ["a"])
    table = utils.summary_table(["a"], np.asarray(results["R_raw"]), results["metrics"])
    assert "backward_transfer           n/a" in table
