"""ReluBackwardAsSign, the joint-graph pass of compiled update steps, and its installation.

The rewrite is checked on aten graphs traced by ``make_fx`` with inductor's decompositions
(the form the pass meets in inductor's joint graph), and once inside a real inductor compile.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch._inductor.decomposition import select_decomp_table
from torch.fx.experimental.proxy_tensor import make_fx

from torchrl_options.objectives._compile_passes import ReluBackwardAsSign, _match_relu_backward
from torchrl_options.objectives.update_step import with_training_passes

aten = torch.ops.aten


def _relu_backward(x, grad):
    return aten.threshold_backward(grad, torch.relu(x), 0)


def _targets(gm: torch.fx.GraphModule) -> list:
    return [n.target for n in gm.graph.nodes if n.op == "call_function"]


def _inputs(device: str = "cpu"):
    x = torch.tensor([-2.0, -0.0, 0.0, 0.5, 3.0, -1.0], device=device)
    grad = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], device=device)
    return x, grad


@pytest.mark.parametrize("decomposed", [True, False], ids=["where-le", "threshold_backward"])
def test_pass_rewrites_the_relu_backward_and_keeps_its_value(decomposed):
    x, grad = _inputs()
    table = select_decomp_table() if decomposed else {}
    gm = make_fx(_relu_backward, decomposition_table=table)(x, grad)
    expected_target = aten.where.self if decomposed else aten.threshold_backward.default
    assert expected_target in _targets(gm)
    ReluBackwardAsSign()(gm.graph)
    gm.recompile()
    targets = _targets(gm)
    assert aten.sign.default in targets and expected_target not in targets
    assert aten.le.Scalar not in targets  # no bool mask left to save
    # relu'(x) * grad: 0 at x <= 0 (both zeros included), grad where x > 0
    torch.testing.assert_close(gm(x, grad), torch.tensor([0.0, 0.0, 0.0, 4.0, 5.0, 0.0]))


def test_pass_leaves_a_mask_of_anything_but_a_relu_output_alone():
    # where(x <= 0, 0, g) on a signed x is not a relu backward: sign(x) would be -1 there.
    x, grad = _inputs()
    gm = make_fx(lambda x, g: torch.where(x <= 0, 0.0, g))(x, grad)
    before = _targets(gm)
    ReluBackwardAsSign()(gm.graph)
    assert _targets(gm) == before
    assert not any(_match_relu_backward(n) for n in gm.graph.nodes)


def test_pass_leaves_other_devices_alone():
    x, grad = _inputs("meta")
    gm = make_fx(_relu_backward, decomposition_table=select_decomp_table())(x, grad)
    before = _targets(gm)
    ReluBackwardAsSign()(gm.graph)
    assert _targets(gm) == before


def test_pass_uuid_is_stable():
    assert ReluBackwardAsSign().uuid() == ReluBackwardAsSign().uuid()


def test_with_training_passes_installs_the_pass_for_inductor_only():
    options = with_training_passes({})["options"]
    assert isinstance(options["joint_custom_pre_pass"], ReluBackwardAsSign)
    assert with_training_passes({"backend": "aot_eager"}) == {"backend": "aot_eager"}
    # a mode becomes the inductor options it stands for (torch.compile takes one or the other)
    kwargs = with_training_passes({"mode": "max-autotune", "fullgraph": False})
    assert "mode" not in kwargs and kwargs["fullgraph"] is False
    assert kwargs["options"]["max_autotune"] is True
    # the caller's own joint pass (or None: off) wins
    off = {"options": {"joint_custom_pre_pass": None}}
    assert with_training_passes(off) == off


class _Recording(ReluBackwardAsSign):
    def __call__(self, graph):
        self.before = sum(_match_relu_backward(n) is not None for n in graph.nodes)
        super().__call__(graph)
        self.after = sum(_match_relu_backward(n) is not None for n in graph.nodes)


@pytest.mark.slow
def test_pass_runs_in_inductor_and_gradients_match_eager():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 8), nn.ReLU(), nn.Linear(8, 1))
    x = torch.randn(16, 3)
    net(x).pow(2).sum().backward()
    expected = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    recording = _Recording()
    # caches off: a cache hit would skip the joint graph, and the recording with it
    options = {"joint_custom_pre_pass": recording, "fx_graph_cache": False}
    step = torch.compile(lambda x: net(x).pow(2).sum(), options=options)
    with torch._functorch.config.patch(enable_autograd_cache=False):
        step(x).backward()
    assert (recording.before, recording.after) == (2, 0)
    for got, want in zip((p.grad for p in net.parameters()), expected):
        torch.testing.assert_close(got, want)
