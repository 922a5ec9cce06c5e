"""Option heads: termination beta, inter-option Q_psi, intra-option Q_phi (shapes, ranges, vmap)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded

from torchrl_options.modules import (
    make_intra_option_critic,
    make_option_value_critic,
    make_termination_head,
)

ACTION = Bounded(-1.0, 1.0, shape=(2,))
BACKBONES = ["mlp", "per_option", "moe"]


def _td(b=16):
    return TensorDict(
        observation=torch.randn(b, 5), action=torch.rand(b, 2) * 2 - 1, batch_size=[b]
    )


def _heads(backbone):
    kw = {"backbone": backbone, "num_cells": 16}
    if backbone == "moe":
        kw.update(num_experts=8, k=2)
    return {
        "termination_prob": make_termination_head(5, 4, **kw),
        "option_value": make_option_value_critic(5, 4, **kw),
        "intra_option_value": make_intra_option_critic(5, ACTION, 4, **kw),
    }


@pytest.mark.parametrize("backbone", BACKBONES)
def test_heads_write_one_value_per_option(backbone):
    heads = _heads(backbone)
    td = _td()
    for key, head in heads.items():
        assert head.out_keys == [key]
        assert head(td)[key].shape == (16, 4)
    beta = td["termination_prob"]
    assert ((beta > 0) & (beta < 1)).all()
    assert heads["intra_option_value"].in_keys == ["observation", "action"]


def test_termination_is_sigmoid_of_logits_hand_computed():
    head = make_termination_head(5, 3, num_cells=4)
    with torch.no_grad():
        for p in head.parameters():
            p.zero_()
        head.module.backbone[-1].bias.copy_(torch.tensor([0.0, 2.0, -1.0]))
    beta = head(_td(2))["termination_prob"]
    torch.testing.assert_close(beta, torch.sigmoid(torch.tensor([0.0, 2.0, -1.0])).expand(2, 3))


def test_intra_option_critic_depends_on_action():
    critic = make_intra_option_critic(5, ACTION, 4, num_cells=16)
    td = _td()
    q1 = critic(td.clone())["intra_option_value"]
    td["action"] = -td["action"]
    assert not torch.allclose(q1, critic(td)["intra_option_value"])


@pytest.mark.parametrize("backbone", BACKBONES)
def test_critics_vmap_over_stacked_parameters_like_loss_ensembles(backbone):
    # What convert_to_functional(expand_dim=2) + vmap in a TorchRL loss does: one call, two
    # parameter sets, no in-place ops on inputs, no data-dependent control flow.
    for key, head in _heads(backbone).items():
        params = TensorDict.from_module(head)
        stacked = torch.stack(
            [params.data, params.data.apply(lambda p: p + 0.1 * torch.randn_like(p))]
        )
        td = _td()

        def call(p, td, head=head, key=key):
            with p.to_module(head):
                return head(td)[key]

        out = torch.vmap(call, (0, None))(stacked, td.clone())
        assert out.shape == (2, 16, 4)
        for i in range(2):
            torch.testing.assert_close(out[i], call(stacked[i], td.clone()), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "build, error, match",
    [
        (lambda: make_termination_head(5, 0), ValueError, "num_options must be an int >= 1"),
        (lambda: make_option_value_critic(5, -1), ValueError, "num_options must be an int >= 1"),
        (lambda: make_intra_option_critic(5, Unbounded(shape=(2,)), 4), TypeError, "action_spec"),
        (lambda: make_termination_head(5, 4, backbone="rnn"), ValueError, "backbone must be"),
        (lambda: make_option_value_critic(Unbounded(shape=()), 4), ValueError, "observation_spec"),
    ],
)
def test_bad_input_raises_naming_the_parameter(build, error, match):
    with pytest.raises(error, match=match):
        build()


@pytest.mark.parametrize("shape", [(5,), (3, 5), (2, 3, 5)])
def test_head_net_runs_any_batch_shape(shape):
    head = make_option_value_critic(5, 4, num_cells=8)
    x = torch.randn(shape)
    torch.testing.assert_close(head.module(x), head.module.backbone(x))
    assert head(TensorDict(observation=x, batch_size=shape[:-1]))[head.out_keys[0]].shape == (
        *shape[:-1],
        4,
    )
