"""SoftOptionCriticLoss over the modular option-critic network (paper §4.3): one expert bank per layer
shared by the inter-option values, the intra-option policies and the terminations.

What the collector acts with must be what the losses train: Q_psi of the option selector is the
loss's first inter-critic after any number of updates, every gate row and expert a component
uses at collection time gets gradient from that component's loss term, and every target moves
under ``SoftUpdate``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_options.modules import make_intra_option_critic, make_modular_option_heads
from torchrl_options.objectives import SoftOptionCriticLoss

N_OBS, N_ACT, N_OPT, CELLS, K, LAYERS = 4, 1, 3, 8, 6, 2
ACTION = Bounded(-1.0, 1.0, shape=(N_ACT,))
TERMS = {
    "option_value": "loss_inter_qvalue",
    "policy": "loss_actor",
    "termination": "loss_termination",
}


def _loss(separate_losses: bool, seed: int = 0):
    torch.manual_seed(seed)
    heads = make_modular_option_heads(
        N_OBS, ACTION, N_OPT, num_layers=LAYERS, num_cells=CELLS, num_experts=K, k=2
    )
    intra = make_intra_option_critic(N_OBS, ACTION, N_OPT, num_cells=CELLS)
    loss = SoftOptionCriticLoss(
        heads.actor,
        intra,
        heads.option_value_critic,
        heads.termination,
        num_options=N_OPT,
        epsilon=0.1,
        separate_losses=separate_losses,
    )
    loss.make_value_estimator(gamma=0.9)
    return heads, loss


def _batch(b: int = 64, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, N_OBS, generator=g),
            "option": torch.randint(N_OPT, (b,), generator=g),
            "action": torch.rand(b, N_ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(b, N_OBS, generator=g),
                "reward": torch.randn(b, 1, generator=g),
                "done": torch.zeros(b, 1, dtype=torch.bool),
                "terminated": torch.zeros(b, 1, dtype=torch.bool),
            },
        },
        [b],
    )


def _gate_rows(heads, component: str) -> range:
    offset = heads.network.gate_offsets[component]
    return range(offset, offset + heads.network.gates_per_component[component])


@pytest.mark.parametrize("separate_losses", [False, True])
def test_selector_acts_on_the_first_inter_critic_after_many_updates(separate_losses):
    heads, loss = _loss(separate_losses)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for step in range(30):
        out = loss(_batch(seed=step))
        optim.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optim.step()
    heads.network.eval()  # no gate noise: both sides deterministic
    obs = torch.randn(256, N_OBS)
    td = TensorDict(observation=obs, batch_size=[256])
    collector_q = heads.option_value_critic(td.clone())["option_value"]
    with torch.no_grad():
        loss_q = loss._vmap_inter(td.clone(), loss.inter_qvalue_network_params)["option_value"]
    # the same numbers up to float rounding: the loss's vmapped kernels may round differently
    # from the collector's plain ones on some CPUs (seen: 6e-8 apart on one machine, 0 on another)
    torch.testing.assert_close(collector_q, loss_q[0])
    top2 = loss_q[0].topk(2, dim=-1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1e-5  # rounding cannot flip these argmaxes
    assert clear.float().mean() > 0.9
    assert (collector_q.argmax(-1) == loss_q[0].argmax(-1))[clear].all()
    # ... and it was trained: the second critic differs from it only in its own readout
    assert not torch.allclose(loss_q[0], loss_q[1])


@pytest.mark.parametrize("separate_losses", [False, True])
def test_each_component_trains_its_gate_rows_at_every_layer_and_the_shared_bank(separate_losses):
    heads, loss = _loss(separate_losses)
    layers = heads.network.moe_layers()
    assert len(layers) == LAYERS
    optimised = {p.data_ptr() for p in loss.parameters()}
    assert all(p.data_ptr() in optimised for p in heads.network.parameters())
    out = loss(_batch())
    for component, term in TERMS.items():
        for p in loss.parameters():
            p.grad = None
        out[term].backward(retain_graph=True)
        for index, layer in enumerate(layers):
            for name in ("weight", "noise_weight"):
                grad = getattr(layer.gate, name).grad
                assert grad is not None, (component, index, name)
                for row in range(heads.network.num_gates):
                    used = row in _gate_rows(heads, component)
                    assert (grad[row].abs().sum() > 0) == used, (component, index, name, row)
            expert_grad = layer.experts.weight1.grad
            trains_bank = component != "option_value" or not separate_losses
            if trains_bank:
                assert expert_grad is not None and expert_grad.abs().sum() > 0, (component, index)
            else:
                assert expert_grad is None or expert_grad.abs().sum() == 0, index
        readout = heads.network.nets[component].readout
        for p in readout.parameters():
            if component == "option_value":  # the critic's readout lives in its ensemble
                grads = [
                    v.grad
                    for k, v in loss.inter_qvalue_network_params.items(True, True)
                    if "readout" in k
                ]
                assert all(g is not None and g[0].abs().sum() > 0 for g in grads), component
            else:
                assert p.grad is not None and p.grad.abs().sum() > 0, component


def test_every_target_tensor_moves_under_soft_update_including_the_shared_bank():
    _, loss = _loss(False)
    updater = SoftUpdate(loss, tau=0.5)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    name = "inter_qvalue_network"
    before = getattr(loss, f"target_{name}_params").clone()
    sum(v for k, v in loss(_batch()).items() if k.startswith("loss_")).backward()
    optim.step()
    updater.step()
    online, target = getattr(loss, f"{name}_params"), getattr(loss, f"target_{name}_params")
    shared = [s.key for s in loss.__dict__["_shared_tensors"][name]]
    assert any("experts" in k for k in shared) and any("gate" in k for k in shared)
    for key, value in target.items(True, True):
        expected = 0.5 * before.get(key) + 0.5 * online.get(key).data
        torch.testing.assert_close(value, expected)
        assert not torch.equal(value, before.get(key)), key
    # the shared entries are the live tensors, not copies
    for s in loss.__dict__["_shared_tensors"][name]:
        live = getattr(loss, s.source).get(s.source_key)
        assert online.get(s.key).data_ptr() == live.data_ptr()


def test_shared_entries_follow_the_live_tensors_after_a_dtype_move():
    heads, loss = _loss(False)
    loss = loss.double()
    name = "inter_qvalue_network"
    for s in loss.__dict__["_shared_tensors"][name]:
        live = getattr(loss, s.source).get(s.source_key)
        entry = getattr(loss, f"{name}_params").get(s.key)
        assert entry.dtype == torch.float64 and entry.data_ptr() == live.data_ptr()
    # the collector's module still reads what the loss trains
    gate = heads.network.moe_layers()[0].gate.weight
    assert gate.dtype == torch.float64


def test_state_dict_round_trip_restores_the_collectors_critic():
    heads, loss = _loss(False, seed=0)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    sum(v for k, v in loss(_batch()).items() if k.startswith("loss_")).backward()
    optim.step()
    state = loss.state_dict()
    # the shared entries are saved once, under the actor's / termination's parameters
    assert not any(k.startswith("inter_qvalue_network_params") and "experts" in k for k in state)
    assert any(k.startswith("target_inter_qvalue_network_params") and "experts" in k for k in state)
    assert any("actor_network_params" in k and "experts" in k for k in state)
    heads2, loss2 = _loss(False, seed=1)
    loss2.load_state_dict(state)
    heads.network.eval()
    heads2.network.eval()
    td = TensorDict(observation=torch.randn(16, N_OBS), batch_size=[16])
    torch.testing.assert_close(
        heads2.option_value_critic(td.clone())["option_value"],
        heads.option_value_critic(td.clone())["option_value"],
    )
    for s in loss2.__dict__["_shared_tensors"]["inter_qvalue_network"]:
        live = getattr(loss2, s.source).get(s.source_key)
        assert loss2.inter_qvalue_network_params.get(s.key).data_ptr() == live.data_ptr()
