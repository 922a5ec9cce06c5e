"""Gate maths against hand-computed values (Shazeer et al. 2017 eqs. 6-9; Lample et al. 2019)."""

import math

import pytest
import torch

from torchrl_options.modules.gates import NoisyTopKGate, SoftmaxGate, cv_squared, smooth_load
from torchrl_options.modules.product_key_gate import ProductKeyTopKGate, _factor


def _phi(z: float) -> float:
    return 0.5 * (1 + math.erf(z / math.sqrt(2)))


def test_cv_squared_hand_values():
    assert cv_squared(torch.tensor([1.0, 1.0, 1.0, 1.0])).item() == pytest.approx(0.0)
    # mean 1, population variance (9 + 1 + 1 + 1) / 4 = 3
    assert cv_squared(torch.tensor([4.0, 0.0, 0.0, 0.0])).item() == pytest.approx(3.0)
    assert cv_squared(torch.tensor([5.0])).item() == 0.0


def test_smooth_load_hand_values():
    # one sample, three experts, k = 1; noisy logits (2, 1, 0), expert 0 is in the top-1
    clean = torch.tensor([[1.5, 1.0, 0.5]])
    noisy = torch.tensor([[2.0, 1.0, 0.0]])
    std = torch.tensor([[1.0, 2.0, 0.5]])
    top = noisy.topk(2, dim=-1).values  # (2, 1)
    load = smooth_load(clean, noisy, std, top, k=1)[0]
    # in the top-k: threshold is the (k+1)-th value (1.0); others: the k-th value (2.0)
    expected = [_phi((1.5 - 1.0) / 1.0), _phi((1.0 - 2.0) / 2.0), _phi((0.5 - 2.0) / 0.5)]
    torch.testing.assert_close(load, torch.tensor(expected))


def test_noisy_topk_balancing_loss_hand_value_without_noise():
    gate = NoisyTopKGate(1, 3, k=1, noisy_gating=False, importance_weight=1.0, load_weight=1.0)
    with torch.no_grad():
        gate.weight[0, 0] = torch.tensor([1.0, 0.0, -1.0])
    x = torch.tensor([[1.0], [1.0], [-1.0], [1.0]])  # experts 0, 0, 2, 0 with weight 1 each
    out = gate(x, torch.zeros(4, dtype=torch.long))
    assert out.indices.flatten().tolist() == [0, 0, 2, 0]
    counts = torch.tensor([3.0, 0.0, 1.0])
    expected = 2 * cv_squared(counts)  # importance == load == counts when k = 1 and no noise
    assert out.balancing_loss.item() == pytest.approx(expected.item())


def test_softmax_gate_is_dense_softmax_per_gate():
    gate = SoftmaxGate(2, 3, num_gates=2)
    x = torch.randn(4, 2)
    index = torch.tensor([0, 1, 1, 0])
    out = gate(x, index)
    expected = torch.stack([torch.softmax(x[n] @ gate.weight[index[n]], -1) for n in range(4)])
    torch.testing.assert_close(out.weights, expected)
    assert out.indices is None and out.balancing_loss.item() == 0.0


@pytest.mark.parametrize(
    "num_experts, grid", [(8, (2, 4)), (16, (4, 4)), (4096, (64, 64)), (7, (1, 7)), (12, (3, 4))]
)
def test_product_key_grid_factorisation(num_experts, grid):
    assert _factor(num_experts) == grid


def test_product_key_topk_is_exact_over_all_experts_in_eval_mode():
    gate = ProductKeyTopKGate(6, 48, k=3, num_gates=2, key_dim=8).eval()
    x = torch.randn(20, 6)
    index = torch.randint(2, (20,))
    out = gate(x, index)
    n1, n2 = gate.grid
    for n in range(20):
        q1, q2 = (x[n] @ gate.query[index[n]]).chunk(2)
        full = (q1 @ gate.keys1[index[n]])[:, None] + (q2 @ gate.keys2[index[n]])[None, :]
        best = full.flatten().topk(3)
        assert sorted(out.indices[n].tolist()) == sorted(best.indices.tolist())
        torch.testing.assert_close(
            out.weights[n].sort().values, best.values.softmax(-1).sort().values
        )
    assert n1 * n2 == 48


def test_gate_construction_errors_name_the_parameter():
    with pytest.raises(ValueError, match=r"k must be in \[1, num_experts=4\]"):
        NoisyTopKGate(3, 4, k=5)
    with pytest.raises(ValueError, match="key_dim"):
        ProductKeyTopKGate(3, 16, k=2, key_dim=3)
    with pytest.raises(ValueError, match="in_features"):
        SoftmaxGate(0, 4)
