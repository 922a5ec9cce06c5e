"""Modular option critic (paper §4.3): shared expert banks per layer, a gate per component/option."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_options.modules import (
    MixtureOfExperts,
    OptionSelector,
    make_modular_option_heads,
    make_option_policy,
    make_option_value_critic,
)
from torchrl_options.modules.modular import ModularOptionNetwork

N, OBS, ACT, CELLS, K, L = 3, 5, 1, 8, 6, 2
ACTION = Bounded(-1.0, 1.0, shape=(ACT,))


def _net(sharing="components", **kw):
    return ModularOptionNetwork(
        OBS, ACT, N, sharing=sharing, num_layers=L, num_cells=CELLS, num_experts=K, k=2, **kw
    )


def _expert_params_per_bank():
    first = K * (OBS * CELLS + CELLS + CELLS * CELLS + CELLS)
    later = K * (CELLS * CELLS + CELLS + CELLS * CELLS + CELLS)
    return first + later * (L - 1)


def _run_all(net, b=128):
    obs = torch.randn(b, OBS)
    option = torch.randint(N, (b,))
    loc, scale = net.nets["policy"](obs, option)
    return (
        net.nets["option_value"](obs).sum()
        + net.nets["termination"](obs).sum()
        + loc.sum()
        + scale.sum()
    )


def test_components_sharing_one_expert_bank_per_layer_and_a_gate_per_component_option():
    net = _net()
    assert net.num_gates == 1 + N + N
    layers = net.moe_layers()
    assert len(layers) == L and all(m.num_gates == 1 + N + N for m in layers)
    expert_ids = {id(p) for m in layers for p in m.experts.parameters()}
    assert (
        sum(p.numel() for p in net.parameters() if id(p) in expert_ids) == _expert_params_per_bank()
    )
    # each component's path holds the very same bank objects
    for c in ("option_value", "policy", "termination"):
        assert list(net.nets[c].trunk.layers) == layers
    assert net.gate_offsets == {"option_value": 0, "policy": 1, "termination": 1 + N}


def test_options_sharing_one_bank_per_component_and_none_has_no_experts():
    net = _net("options")
    layers = net.moe_layers()
    assert len(layers) == 3 * L
    assert sorted(m.num_gates for m in layers) == sorted([1] * L + [N] * L + [N] * L)
    expert = sum(p.numel() for m in layers for p in m.experts.parameters())
    assert expert == 3 * _expert_params_per_bank()
    dense = _net("none")
    assert dense.moe_layers() == []
    assert _run_all(dense).isfinite()


@pytest.mark.parametrize("sharing", ["components", "options"])
def test_every_gate_and_every_expert_gets_gradient_and_gates_differ(sharing):
    torch.manual_seed(0)
    net = _net(sharing)
    _run_all(net).backward()
    for layer in net.moe_layers():
        grad = layer.gate.weight.grad
        for g in range(layer.num_gates):
            assert grad[g].abs().sum() > 0, f"gate {g} got no gradient"
        for e in range(K):
            assert layer.experts.weight1.grad[e].abs().sum() > 0, f"expert {e} got no gradient"
        # the gates are distinct parameter sets: their gradients differ
        if layer.num_gates > 1:
            assert not torch.allclose(grad[0], grad[-1])


def test_components_subset_and_standalone_heads_compose_a_policy():
    heads = make_modular_option_heads(
        OBS, ACTION, N, components=("policy", "termination"), num_cells=CELLS, num_experts=K
    )
    assert heads.option_value_critic is None
    assert heads.network.num_gates == 2 * N
    policy = make_option_policy(
        heads.actor,
        heads.termination,
        make_option_value_critic(OBS, N, num_cells=8),
        OptionSelector(N),
    )
    td = TensorDict(
        observation=torch.randn(4, OBS),
        option=torch.zeros(4, dtype=torch.long),
        is_init=torch.ones(4, 1, dtype=torch.bool),
        batch_size=[4],
    )
    out = policy(td)
    assert out["action"].shape == (4, ACT) and out["termination_prob"].shape == (4, N)


def test_policy_components_share_experts_with_the_option_value_critic():
    heads = make_modular_option_heads(OBS, ACTION, N, num_cells=CELLS, num_experts=K)
    actor_params = {id(p) for p in heads.actor.parameters()}
    critic_params = {id(p) for p in heads.option_value_critic.parameters()}
    shared = actor_params & critic_params
    experts = {id(p) for m in heads.network.moe_layers() for p in m.experts.parameters()}
    assert experts <= shared
    assert all(isinstance(m, MixtureOfExperts) for m in heads.network.moe_layers())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"sharing": "all"}, "sharing must be"),
        ({"components": ("policy", "critic")}, "components must be"),
        ({"num_layers": 0}, "num_layers must be"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    base = {"sharing": "components", "num_layers": L}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ModularOptionNetwork(OBS, ACT, N, num_cells=CELLS, num_experts=K, **base)
    with pytest.raises(ValueError, match="num_options must be"):
        ModularOptionNetwork(OBS, ACT, 0)
