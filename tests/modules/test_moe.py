"""MixtureOfExperts: eq. 5 against an explicit loop, routing, gradients, sharing, bad input."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from torchrl_options.modules import MixtureOfExperts, moe_balancing_loss, moe_expert_usage

GATES = ["softmax", "topk", "product_key"]


def _make(gate: str, num_experts: int = 8, k: int | None = 2, **kwargs) -> MixtureOfExperts:
    moe = MixtureOfExperts(
        5, 3, num_experts, None if gate == "softmax" else k, hidden_features=7, gate=gate, **kwargs
    )
    # Non-zero gate weights so routing depends on the input (top-k gates start at zero).
    with torch.no_grad():
        for p in moe.gate.parameters():
            p.normal_()
    return moe


def _expert_by_loop(moe: MixtureOfExperts, x: torch.Tensor, i: int) -> torch.Tensor:
    bank = moe.experts
    hidden = torch.relu(x @ bank.weight1[i] + bank.bias1[i])
    return hidden @ bank.weight2[i] + bank.bias2[i]


def _gate_weights_by_loop(
    moe: MixtureOfExperts, x: torch.Tensor, gate_index: torch.Tensor
) -> torch.Tensor:
    """Full ``[N, K]`` gate values, written out sample by sample (eval mode, no noise)."""
    gate = moe.gate
    rows = []
    for n in range(x.shape[0]):
        g = int(gate_index[n])
        if moe.gate_kind == "softmax":
            rows.append(torch.softmax(x[n] @ gate.weight[g], -1))
            continue
        if moe.gate_kind == "topk":
            logits = x[n] @ gate.weight[g]
        else:
            q = x[n] @ gate.query[g]
            q1, q2 = q.chunk(2)
            s1, s2 = q1 @ gate.keys1[g], q2 @ gate.keys2[g]
            logits = (s1[:, None] + s2[None, :]).flatten()  # expert (i, j) -> i * n2 + j
        top = logits.topk(moe.k)
        row = torch.zeros(moe.num_experts)
        row[top.indices] = torch.softmax(top.values, -1)
        rows.append(row)
    return torch.stack(rows)


@pytest.mark.parametrize("gate", GATES)
@pytest.mark.parametrize("num_gates", [1, 3])
@pytest.mark.parametrize("batch", [1, 3, 9])  # <= num_gates: per-sample weights; more: all gates
def test_output_equals_explicit_sum_of_gated_experts(gate, num_gates, batch):
    moe = _make(gate, num_experts=12, num_gates=num_gates).eval()
    x = torch.randn(batch, 5)
    gate_index = torch.randint(num_gates, (batch,))
    y = moe(x, gate_index if num_gates > 1 else None)
    weights = _gate_weights_by_loop(moe, x, gate_index)
    expected = torch.stack(
        [
            sum(weights[n, i] * _expert_by_loop(moe, x[n], i) for i in range(moe.num_experts))
            for n in range(batch)
        ]
    )
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("gate", ["topk", "product_key"])
@pytest.mark.parametrize("k", [1, 2, 5])
def test_topk_gate_has_exactly_k_nonzeros_per_row(gate, k):
    moe = _make(gate, num_experts=16, k=k).train()
    out = moe.gate(torch.randn(32, 5), torch.zeros(32, dtype=torch.long))
    assert out.indices.shape == (32, k)
    # k distinct experts, each with a strictly positive weight summing to one
    assert all(len(set(row.tolist())) == k for row in out.indices)
    assert (out.weights > 0).all()
    torch.testing.assert_close(out.weights.sum(-1), torch.ones(32))


@pytest.mark.parametrize("gate", ["topk", "product_key"])
def test_sparse_and_dense_dispatch_agree(gate):
    moe = _make(gate, num_experts=16).eval()
    x = torch.randn(10, 5)
    sparse = moe(x)
    moe.dispatch = "dense"
    torch.testing.assert_close(moe(x), sparse, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("gate", ["topk", "product_key"])
def test_dense_dispatch_gives_the_sparse_gradients(gate):
    # unselected experts get exact zeros either way; the rest agree to float rounding
    grads = {}
    for dispatch in ("sparse", "dense"):
        torch.manual_seed(0)
        moe = _make(gate, num_experts=16).eval()
        moe.dispatch = dispatch
        torch.manual_seed(1)
        moe(torch.randn(10, 5)).square().sum().backward()
        # (the gate's noise weights are unused in eval mode: no gradient in either)
        grads[dispatch] = {n: p.grad for n, p in moe.named_parameters() if p.grad is not None}
    assert grads["dense"].keys() == grads["sparse"].keys()
    for name, grad in grads["sparse"].items():
        torch.testing.assert_close(grads["dense"][name], grad, rtol=1e-5, atol=1e-6)
        assert ((grads["dense"][name] == 0) == (grad == 0)).all() or "gate" in name, name


def test_a_non_finite_unselected_expert_does_not_reach_the_dense_output():
    moe = _make("topk", num_experts=16).eval()
    x = torch.randn(3, 5)  # 6 routing slots: some of the 16 experts are unused
    used = set(moe.gate(x, torch.zeros(3, dtype=torch.long)).indices.reshape(-1).tolist())
    unused = next(e for e in range(16) if e not in used)
    with torch.no_grad():
        moe.experts.bias2[unused] = float("inf")
    for dispatch in ("sparse", "dense"):
        moe.dispatch = dispatch
        assert torch.isfinite(moe(x)).all(), dispatch


@pytest.mark.parametrize(
    "num_experts, sparse_grad, expected",
    [(16, False, "dense"), (64, False, "dense"), (65, False, "sparse"), (16, True, "sparse")],
)
def test_auto_dispatch_runs_every_expert_only_where_that_is_faster(
    num_experts, sparse_grad, expected
):
    moe = MixtureOfExperts(5, 3, num_experts, 2, dispatch="auto", sparse_grad=sparse_grad)
    assert moe.dispatch == expected


def test_the_modular_network_dispatches_automatically_unless_told():
    from torchrl_options.modules.modular import ModularOptionNetwork

    auto = ModularOptionNetwork(5, 1, 2, num_cells=8, num_experts=16)
    assert {m.dispatch for m in auto.moe_layers()} == {"dense"}
    told = ModularOptionNetwork(5, 1, 2, num_cells=8, num_experts=16,
                                moe_kwargs={"dispatch": "sparse"})  # fmt: skip
    assert {m.dispatch for m in told.moe_layers()} == {"sparse"}


@pytest.mark.parametrize("gate", GATES)
def test_gradients_reach_selected_experts_and_every_gate(gate):
    num_gates = 3
    moe = _make(gate, num_experts=16, num_gates=num_gates).train()
    x = torch.randn(64, 5)
    gate_index = torch.arange(64) % num_gates
    y = moe(x, gate_index)
    (y.pow(2).sum() + moe.balancing_loss()).backward()
    used = torch.zeros(16, dtype=torch.bool)
    if gate == "softmax":
        used[:] = True
    else:
        with torch.no_grad():
            used[moe.gate(x, gate_index).indices.unique()] = True
    grad_norm = moe.experts.weight1.grad.flatten(1).norm(dim=1)
    assert (grad_norm[used] > 0).all()
    if gate != "softmax":
        assert (grad_norm[~used] == 0).all(), "an expert that was not selected got gradient"
    for name, param in moe.gate.named_parameters():
        per_gate = param.grad.flatten(1).norm(dim=1)
        assert (per_gate > 0).all(), f"gate parameter {name} of some gate got no gradient"


def test_sparse_grad_matches_dense_grad_and_sgd_steps():
    dense = _make("product_key", num_experts=64).train()
    sparse = _make("product_key", num_experts=64, sparse_grad=True).train()
    sparse.load_state_dict(dense.state_dict())
    x = torch.randn(20, 5)
    torch.manual_seed(1)
    dense(x).sum().backward()
    torch.manual_seed(1)
    sparse(x).sum().backward()
    assert sparse.experts.weight1.grad.is_sparse
    torch.testing.assert_close(sparse.experts.weight1.grad.to_dense(), dense.experts.weight1.grad)
    before = sparse.experts.weight1.detach().clone()
    torch.optim.SGD(sparse.experts.parameters(), lr=0.1).step()
    torch.testing.assert_close(
        sparse.experts.weight1.detach(), before - 0.1 * dense.experts.weight1.grad
    )


def test_balancing_loss_is_larger_for_collapsed_than_uniform_routing():
    torch.manual_seed(0)
    x = torch.randn(256, 5)
    uniform = MixtureOfExperts(5, 3, 8, k=2, noisy_gating=True).train()  # zero-init gate: uniform
    collapsed = MixtureOfExperts(5, 3, 8, k=2, noisy_gating=True).train()
    with torch.no_grad():
        collapsed.gate.weight.zero_()
        collapsed.gate.weight[0, :, :2] = 0.0
        collapsed.gate.weight[0, 0, :2] = 50.0  # experts 0 and 1 win whenever x_0 > 0 ...
        collapsed.gate.weight[0, 0, 2:] = -50.0
    x_pos = x.abs() + 1.0  # ... which is always
    uniform(x_pos)
    collapsed(x_pos)
    low, high = uniform.balancing_loss().item(), collapsed.balancing_loss().item()
    assert high > 10 * max(low, 1e-3), (low, high)
    usage = collapsed.expert_usage()[0]
    torch.testing.assert_close(usage[:2], torch.full((2,), 0.5))


def test_per_option_gates_route_same_input_to_different_experts_with_one_expert_set():
    moe = MixtureOfExperts(5, 3, 16, k=2, num_gates=2).eval()
    with torch.no_grad():
        moe.gate.weight[0, 0, 3] = 100.0  # option 0 prefers expert 3
        moe.gate.weight[1, 0, 11] = 100.0  # option 1 prefers expert 11
    x = torch.ones(1, 5).expand(2, 5)
    out = moe.gate(x, torch.tensor([0, 1]))
    assert out.indices[0, 0] == 3 and out.indices[1, 0] == 11
    y = moe(x, torch.tensor([0, 1]))
    assert not torch.allclose(y[0], y[1])
    # the expert bank is one set whatever the number of gates
    expert_params = sum(p.numel() for p in moe.experts.parameters())
    single = MixtureOfExperts(5, 3, 16, k=2, num_gates=1)
    assert expert_params == sum(p.numel() for p in single.experts.parameters())
    assert moe.gate.weight.shape[0] == 2


def test_works_in_tensordict_sequential_and_reports_usage():
    moe = MixtureOfExperts(4, 6, 8, k=2, num_gates=2)
    net = TensorDictSequential(
        TensorDictModule(moe, in_keys=["observation", "option"], out_keys=["hidden"]),
        TensorDictModule(torch.nn.Linear(6, 1), in_keys=["hidden"], out_keys=["value"]),
    )
    td = TensorDict(
        {"observation": torch.randn(3, 5, 4), "option": torch.randint(2, (3, 5))}, [3, 5]
    )
    out = net(td)
    assert out["value"].shape == (3, 5, 1)
    usage = moe_expert_usage(net)
    (usage_tensor,) = usage.values()
    assert usage_tensor.shape == (2, 8)
    torch.testing.assert_close(usage_tensor.sum(-1), torch.ones(2))
    assert moe_balancing_loss(net).requires_grad


def test_vmap_runs_and_records_nothing():
    moe = MixtureOfExperts(4, 2, 8, k=2, noisy_gating=False).eval()
    x = torch.randn(3, 6, 4)
    y = torch.vmap(moe)(x)
    torch.testing.assert_close(y, torch.stack([moe(x[i]) for i in range(3)]))
    fresh = MixtureOfExperts(4, 2, 8, k=2, noisy_gating=False).eval()
    torch.vmap(fresh)(x)
    assert fresh._last_routing is None and fresh.expert_usage().sum() == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_experts": 4, "k": 5}, r"k must be .*\[1, num_experts=4\]"),
        ({"num_experts": 4, "k": 0}, r"k must be .*\[1, num_experts=4\]"),
        ({"num_experts": 0, "k": 1}, "num_experts must be an int >= 1"),
        ({"num_experts": 4, "k": 2, "gate": "argmax"}, "gate must be one of"),
        ({"num_experts": 4, "k": None, "gate": "topk"}, "needs k"),
        ({"num_experts": 4, "k": 2, "num_gates": 0}, "num_gates must be an int >= 1"),
        ({"num_experts": 4, "k": 2, "dispatch": "loop"}, "dispatch must be"),
    ],
)
def test_bad_construction_names_the_parameter(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        MixtureOfExperts(5, 3, **kwargs)


def test_bad_forward_inputs_name_the_parameter():
    moe = MixtureOfExperts(5, 3, 8, k=2, num_gates=2)
    with pytest.raises(ValueError, match="in_features=5"):
        moe(torch.randn(4, 6), torch.zeros(4, dtype=torch.long))
    with pytest.raises(IndexError, match=r"\[0, 1\]"):
        moe(torch.randn(4, 5), torch.tensor([0, 1, 2, 0]))
    with pytest.raises(ValueError, match="gate_index is required"):
        moe(torch.randn(4, 5))
    with pytest.raises(ValueError, match="gate_in_features"):
        MixtureOfExperts(5, 3, 8, k=2, gate_in_features=2)(torch.randn(4, 5))


@pytest.mark.parametrize(
    "gate_index",
    [
        torch.tensor([0.7, 1.0, 0.0, 1.0]),  # .long() would route 0.7 to gate 0
        torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=torch.float64),  # integral floats too
        torch.tensor([[0.0], [1.0], [0.0], [1.0]]),  # [*B, 1]
        torch.tensor([True, False, True, False]),
    ],
    ids=["fractional", "integral-float64", "column", "bool"],
)
def test_non_integer_gate_index_is_refused(gate_index):
    moe = MixtureOfExperts(5, 3, 8, k=2, num_gates=2)
    with pytest.raises(TypeError, match=r"gate_index .*must be an integer tensor.*dtype=torch\."):
        moe(torch.randn(4, 5), gate_index)
    moe(torch.randn(4, 5), gate_index.to(torch.int32).reshape(4))  # other integer dtypes: fine


def test_gate_can_read_a_different_input_than_the_experts():
    moe = MixtureOfExperts(5, 3, 8, k=2, gate_in_features=2).eval()
    with torch.no_grad():
        moe.gate.weight.normal_()
    x = torch.randn(6, 5)
    context = torch.randn(6, 2)
    expected_idx = moe.gate(context, torch.zeros(6, dtype=torch.long)).indices
    moe(x, gate_input=context)
    usage = torch.zeros(8)
    usage.index_add_(0, expected_idx.flatten(), torch.ones(12))
    torch.testing.assert_close(moe.expert_usage()[0], usage / 12)


def test_no_balancing_loss_is_computed_without_grad_mode():
    moe = _make("topk", num_experts=8).train()
    with torch.no_grad():
        moe(torch.randn(16, 5))
    assert moe.balancing_loss().item() == 0.0
    moe(torch.randn(16, 5))
    assert moe.balancing_loss().requires_grad


@pytest.mark.parametrize("gate", ["topk", "product_key"])
def test_no_grad_routing_equals_grad_mode_routing(gate):
    # Without grad the top-k gate skips the (k+1)-th value the load estimate needs; the
    # routing itself must not change.
    moe = _make(gate, num_experts=12, num_gates=3).eval()
    x, gate_index = torch.randn(10, 5), torch.randint(3, (10,))
    with_grad = moe.gate(x, gate_index)
    with torch.no_grad():
        without = moe.gate(x, gate_index)
        y = moe(x, gate_index)
    assert torch.equal(with_grad.indices, without.indices)
    torch.testing.assert_close(with_grad.weights.detach(), without.weights)
    torch.testing.assert_close(y, moe(x, gate_index).detach())


def test_single_sample_gate_index_is_range_checked():
    moe = _make("topk", num_gates=3)
    with pytest.raises(IndexError, match=r"\[0, 2\]"):
        moe(torch.randn(1, 5), torch.tensor([3]))
    with pytest.raises(IndexError, match=r"\[0, 2\]"):
        moe(torch.randn(5), torch.tensor(-1))
