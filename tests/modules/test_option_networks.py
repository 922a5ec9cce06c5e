"""OptionwiseMLP (per-option dense weights) and OptionMoE (gate per option, shared experts)."""

import pytest
import torch

from torchrl_options.modules.option_networks import OptionMoE, OptionwiseMLP


def test_optionwise_linear_hand_computed():
    net = OptionwiseMLP(2, 1, num_options=2, depth=0)
    with torch.no_grad():
        net.weights[0].copy_(torch.tensor([[[1.0], [2.0]], [[-1.0], [0.5]]]))  # [n=2, in=2, out=1]
        net.biases[0].copy_(torch.tensor([[0.0], [10.0]]))
    x = torch.tensor([[1.0, 1.0], [2.0, -2.0]])
    # option 0: x @ [1, 2] + 0; option 1: x @ [-1, 0.5] + 10
    expected_all = torch.tensor([[[3.0], [9.5]], [[-2.0], [7.0]]])
    torch.testing.assert_close(net(x), expected_all)
    torch.testing.assert_close(net(x, torch.tensor([1, 0])), torch.tensor([[9.5], [-2.0]]))


def test_optionwise_mlp_equals_one_mlp_per_option():
    net = OptionwiseMLP(3, 2, num_options=4, num_cells=5, depth=2)
    x = torch.randn(6, 3)
    option = torch.tensor([0, 1, 2, 3, 3, 1])
    out = net(x, option)
    for i in range(6):  # reference: run the weights of sample i's option as an ordinary MLP
        w = option[i]
        h = x[i]
        for layer, (weight, bias) in enumerate(zip(net.weights, net.biases)):
            h = h @ weight[w] + bias[w]
            if layer < len(net.weights) - 1:
                h = torch.relu(h)
        torch.testing.assert_close(out[i], h)


def test_option_moe_all_options_equals_per_option_calls():
    net = OptionMoE(3, 2, num_options=3, num_experts=6, k=2, num_cells=8).eval()
    with torch.no_grad():
        net.moe.gate.weight.normal_()
    x = torch.randn(5, 3)
    all_options = net(x)
    assert all_options.shape == (5, 3, 2)
    for w in range(3):
        torch.testing.assert_close(all_options[:, w], net(x, torch.full((5,), w)))
    assert not torch.allclose(all_options[:, 0], all_options[:, 1])  # gates differ per option


def test_option_moe_experts_shared_gates_per_option():
    one = OptionMoE(5, 2, num_options=1, num_experts=16, k=2, num_cells=32)
    many = OptionMoE(5, 2, num_options=8, num_experts=16, k=2, num_cells=32)

    def count(module):
        return sum(p.numel() for p in module.parameters())

    expert_params = 16 * (5 * 32 + 32 + 32 * 2 + 2)
    assert count(one.moe.experts) == count(many.moe.experts) == expert_params
    assert count(many.moe.gate) == 8 * count(one.moe.gate)


@pytest.mark.parametrize("cls", [OptionwiseMLP, OptionMoE])
def test_bad_num_options_raises(cls):
    with pytest.raises(ValueError, match="num_options must be an int >= 1"):
        cls(3, 2, num_options=0)
