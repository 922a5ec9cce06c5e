"""ContinualDiagnostics: hand-computed option usage, expert overlap, cosine stats; checkpoints; plots."""

import json
import math

import numpy as np
import pytest
import torch
from matplotlib.image import imread
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_options.evaluation import ContinualDiagnostics
from torchrl_options.modules import make_intra_option_actor, moe_expert_usage

TASKS = ["balance", "swingup", "balance_sparse"]


def _diagnostics(**kwargs):
    return ContinualDiagnostics(TASKS, num_options=2, task_boundaries=[100, 200], **kwargs)


def _filled():
    diag = _diagnostics()
    diag.record_options(0, torch.tensor([[0], [0], [0], [1]]))
    diag.record_options(1, torch.tensor([1.0, 1.0, 0.0, 1.0]))  # float-typed path
    usage = torch.tensor([[0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    diag.record_expert_usage(0, {"moe": usage})
    diag.record_expert_usage(1, {"moe": usage.flip(-1)})
    for frame, value in [(50, 0.5), (100, -0.5), (150, float("nan")), (160, -0.2), (250, 0.1)]:
        diag.record_grad_cosine(frame, value)
    return diag


def _assert_png(path):
    with open(path, "rb") as file:
        assert file.read(8) == b"\x89PNG\r\n\x1a\n"
    image = imread(path)
    assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0


def test_option_frequencies_accumulate_per_task_and_cast_float_options():
    diag = _filled()
    diag.record_options(0, torch.tensor([1, 1, 0, 0]))  # task 0 now: 5 x option 0, 3 x option 1
    usage = diag.option_usage()
    np.testing.assert_allclose(usage[:2], [[5 / 8, 3 / 8], [1 / 4, 3 / 4]])
    assert np.isnan(usage[2]).all()  # no frame on task 2 yet
    summary = diag.to_dict()["option_usage"]
    assert summary["counts"] == [[5, 3], [1, 3], []]
    assert summary["frequency"][2] == [None, None]


def test_num_options_none_infers_width_from_largest_option():
    diag = ContinualDiagnostics(["a", "b"])
    diag.record_options(0, [0, 2])
    diag.record_options(1, [1])
    np.testing.assert_allclose(diag.option_usage(), [[0.5, 0.0, 0.5], [0.0, 1.0, 0.0]])


def test_expert_overlap_is_one_for_identical_usage_and_zero_for_disjoint_experts():
    diag = _diagnostics()
    same = torch.tensor([[0.25, 0.75, 0.0], [0.0, 0.5, 0.5]])
    diag.record_expert_usage(0, {"moe": same})
    diag.record_expert_usage(1, {"moe": same})
    # task 2: gate 0 on expert 2 only (disjoint from 0, 1); gate 1 half overlapping
    diag.record_expert_usage(2, {"moe": torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])})
    overlap = diag.expert_overlap()["moe"]  # [G, T, T]
    np.testing.assert_allclose(overlap[0], [[1, 1, 0], [1, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(overlap[1], [[1, 1, 0.5], [1, 1, 0.5], [0.5, 0.5, 1]])
    summary = diag.to_dict()["expert_usage"]["moe"]
    assert summary["mean_overlap"] == pytest.approx([1 / 3, 2 / 3])  # mean off-diagonal
    assert summary["mean_overlap_all_gates"] == pytest.approx(0.5)
    assert summary["usage"][0] == same.tolist()


def test_overlap_is_undefined_for_unrecorded_tasks_and_unused_gates():
    diag = _diagnostics()
    diag.record_expert_usage(0, {"moe": torch.tensor([[1.0, 0.0], [0.0, 0.0]])})
    diag.record_expert_usage(1, {"moe": torch.tensor([[2.0, 2.0], [0.0, 1.0]])})  # rows normalised
    summary = diag.to_dict()["expert_usage"]["moe"]
    assert summary["overlap"][0][0] == [1.0, 0.5, None]  # task 2 not recorded
    assert summary["overlap"][1][0] == [None, None, None]  # gate 1 unused on task 0
    assert summary["mean_overlap"] == [0.5, None]
    assert summary["usage"][2] == [[None, None], [None, None]]


def test_grad_cosine_per_task_means_and_negative_fractions_ignore_nan():
    cosine = _filled().to_dict()["grad_cosine"]
    # task 0: frames 50, 100 (a batch ending at the boundary belongs to the task before it);
    # task 1: 160 (150 is NaN: no memory yet); task 2: 250
    assert cosine["per_task"]["num_points"] == [2, 1, 1]
    assert cosine["per_task"]["mean"] == pytest.approx([0.0, -0.2, 0.1])
    assert cosine["per_task"]["fraction_negative"] == pytest.approx([0.5, 1.0, 0.0])
    assert cosine["num_points"] == 4 and cosine["mean"] == pytest.approx(-0.1 / 4)
    assert cosine["fraction_negative"] == pytest.approx(0.5)
    assert cosine["curve"]["frames"] == [50, 100, 160, 250]


def test_grad_cosine_without_boundaries_reports_no_per_task_stats_and_bins_long_curves():
    diag = ContinualDiagnostics(["a", "b"])
    for frame in range(1200):
        diag.record_grad_cosine(frame, 0.5)
    cosine = diag.to_dict()["grad_cosine"]
    assert cosine["per_task"] is None and cosine["mean"] == pytest.approx(0.5)
    assert len(cosine["curve"]["values"]) <= 500 and cosine["curve"]["frames"][0] == 1
    empty = ContinualDiagnostics(["a"]).to_dict()["grad_cosine"]
    assert empty["mean"] is None and empty["per_task"]["mean"] == [None]


def test_state_dict_round_trips_through_weights_only_torch_load_and_json(tmp_path):
    diag = _filled()
    torch.save({"diagnostics": diag.state_dict()}, tmp_path / "ckpt.pt")
    state = torch.load(tmp_path / "ckpt.pt", weights_only=True)["diagnostics"]
    json.dumps(state, allow_nan=False)
    restored = _diagnostics()
    restored.load_state_dict(state)
    assert restored.to_dict() == diag.to_dict()
    json.dumps(restored.to_dict(), allow_nan=False)  # results.json: no NaN anywhere
    restored.record_expert_usage(2, {"moe": torch.eye(2, 4)})  # shapes were restored too
    with pytest.raises(ValueError, match="number of gates or experts changed"):
        restored.record_expert_usage(2, {"moe": torch.eye(3, 4)})
    with pytest.raises(ValueError, match="state was recorded for"):
        ContinualDiagnostics(TASKS[:2], num_options=2, task_boundaries=[100]).load_state_dict(state)


def test_plots_are_written_and_empty_ones_skipped(tmp_path):
    paths = _filled().plot(tmp_path / "diag")
    assert [p.name for p in paths] == [
        "option_usage.png",
        "expert_usage_by_task.png",
        "expert_overlap.png",
        "grad_cosine.png",
    ]
    for path in paths:
        _assert_png(path)
    assert _diagnostics().plot(tmp_path / "empty") == []
    only_options = _diagnostics()
    only_options.record_options(0, [0, 1])
    only_options.record_expert_usage(0, {"moe": torch.eye(2)})  # one task: no overlap plot
    names = [p.name for p in only_options.plot(tmp_path / "some")]
    assert names == ["option_usage.png", "expert_usage_by_task.png"]


def test_many_experts_plot_shows_the_most_used_ones(tmp_path):
    diag = ContinualDiagnostics(["a", "b"], max_plot_experts=8)
    usage = torch.softmax(torch.randn(2, 2, 1024), dim=-1)
    diag.record_expert_usage(0, {"layer0": usage[0], "layer1": usage[1]})
    diag.record_expert_usage(1, {"layer0": usage[1], "layer1": usage[0]})
    paths = diag.plot(tmp_path)
    assert [p.name for p in paths] == ["expert_usage_by_task.png", "expert_overlap.png"]
    _assert_png(paths[0])


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda d: d.record_options(3, [0]), IndexError, r"task_index must be in \[0, 3\)"),
        (lambda d: d.record_options(-1, [0]), IndexError, "task_index"),
        (lambda d: d.record_options(0, [0, 2]), ValueError, r"options must lie in \[0, 2\)"),
        (lambda d: d.record_options(0, [0.5]), ValueError, "whole option indices"),
        (lambda d: d.record_expert_usage(0, {}), ValueError, "usage is empty"),
        (
            lambda d: d.record_expert_usage(0, {"moe": torch.ones(4)}),
            ValueError,
            r"usage\['moe'\] must be \[num_gates, num_experts\]",
        ),
        (
            lambda d: d.record_expert_usage(0, {"moe": -torch.ones(2, 4)}),
            ValueError,
            "finite and non-negative",
        ),
        (lambda d: d.record_grad_cosine(10, 1.5), ValueError, r"value must be a cosine"),
        (lambda d: d.record_grad_cosine(-1, 0.0), ValueError, "frame must be"),
    ],
)
def test_bad_input_raises_errors_naming_the_parameter(call, error, match):
    with pytest.raises(error, match=match):
        call(_diagnostics())


def test_changing_gates_or_layers_between_records_raises():
    diag = _diagnostics()
    diag.record_expert_usage(0, {"moe": torch.ones(2, 4) / 4})
    with pytest.raises(ValueError, match=r"\[num_gates, num_experts\] = \[3, 4\].*earlier"):
        diag.record_expert_usage(1, {"moe": torch.ones(3, 4) / 4})
    with pytest.raises(ValueError, match="usage names layers"):
        diag.record_expert_usage(1, {"other": torch.ones(2, 4) / 4})


def test_constructor_rejects_bad_arguments():
    with pytest.raises(ValueError, match="tasks must name"):
        ContinualDiagnostics([])
    with pytest.raises(ValueError, match="num_options"):
        ContinualDiagnostics(TASKS, num_options=0)
    with pytest.raises(ValueError, match="task_boundaries must be 2 increasing"):
        ContinualDiagnostics(TASKS, task_boundaries=[100])
    with pytest.raises(ValueError, match="task_boundaries must be 2 increasing"):
        ContinualDiagnostics(TASKS, task_boundaries=[200, 100])


def test_records_real_moe_actor_routing_per_task():
    actor = make_intra_option_actor(
        5, Bounded(-1.0, 1.0, shape=(1,)), 2, num_experts=4, k=1, num_cells=8
    )
    actor.eval()  # clean routing, as the recipe records it
    gate = actor.module[0].module.backbone.moe.gate
    diag = ContinualDiagnostics(["a", "b"], num_options=2)
    for task, experts in enumerate([(1, 3), (2, 3)]):  # option 0 moves to expert 2 on task b
        with torch.no_grad():  # the constant input feature 0 picks each option's expert
            gate.weight.zero_()
            gate.weight[0, 0, experts[0]] = 10.0
            gate.weight[1, 0, experts[1]] = 10.0
        obs = torch.randn(16, 5)
        obs[:, 0] = 1.0
        option = torch.full((16, 1), 0).long()
        option[8:] = 1
        with torch.no_grad():
            actor(TensorDict(observation=obs, option=option.squeeze(-1), batch_size=[16]))
        diag.record_options(task, option)
        diag.record_expert_usage(task, moe_expert_usage(actor))
    ((name, layer),) = diag.to_dict()["expert_usage"].items()
    assert "moe" in name
    assert layer["usage"][0] == [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    assert layer["mean_overlap"] == [0.0, 1.0]  # option 0 moved experts, option 1 shared
    assert diag.to_dict()["option_usage"]["frequency"] == [[0.5, 0.5], [0.5, 0.5]]
    assert not math.isnan(layer["mean_overlap_all_gates"])
