"""Intra-option actor: ProbabilisticActor contract, shared experts, per-option gates, gradients."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_options.modules import LeadingFeatures, make_intra_option_actor

ACTION = Bounded(-2.0, 2.0, shape=(2,))


def _td(b=64, n=4, obs=5):
    return TensorDict(
        observation=torch.randn(b, obs), option=torch.randint(n, (b,)), batch_size=[b]
    )


@pytest.mark.parametrize("backbone", ["moe", "per_option"])
def test_actor_contract_keys_shapes_bounds(backbone):
    actor = make_intra_option_actor(5, ACTION, 4, backbone=backbone, num_experts=8, num_cells=16)
    actor.eval()  # noisy gating re-draws its noise at every call in training mode
    assert isinstance(actor, ProbabilisticActor)
    assert set(actor.in_keys) == {"observation", "option"}
    td = actor(_td())
    assert td["action"].shape == (64, 2) and td["action_log_prob"].shape == (64,)
    assert (td["action"].abs() <= 2.0).all()
    torch.testing.assert_close(
        actor.get_dist(td.select("observation", "option")).log_prob(td["action"]),
        td["action_log_prob"],
    )


def test_deterministic_action_is_squashed_mean():
    actor = make_intra_option_actor(5, ACTION, 4, backbone="per_option", num_cells=16)
    td = _td(8)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td.clone())
    # TanhNormal with bounds [-2, 2]: action = 2 * tanh(loc)
    torch.testing.assert_close(out["action"], 2.0 * torch.tanh(out["loc"]))


def test_action_is_reparametrised():
    actor = make_intra_option_actor(5, ACTION, 4, num_experts=8, num_cells=16)
    actor(_td())["action"].sum().backward()
    grads = [p.grad for p in actor.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_moe_actor_one_expert_set_a_gate_per_option_every_part_gets_gradient():
    torch.manual_seed(0)
    actor = make_intra_option_actor(5, ACTION, 4, num_experts=8, k=2, num_cells=16)
    moe = actor.module[0].module.backbone.moe
    experts = dict(moe.experts.named_parameters())
    # One expert set, whatever the number of options: K * (in*h + h + h*out + out) with out = 2 * action_dim
    assert sum(p.numel() for p in experts.values()) == 8 * (5 * 16 + 16 + 16 * 4 + 4)
    assert moe.gate.weight.shape == (4, 5, 8)  # one gate per option
    named = dict(actor.named_parameters())
    gate_names = [n for n in named if ".gate." in n]
    expert_names = [n for n in named if ".experts." in n]
    assert set(gate_names) | set(expert_names) == set(named)  # nothing else in the trunk
    td = _td(256)
    out = actor(td)
    (out["action"] ** 2).sum().backward()
    for w in range(4):
        assert moe.gate.weight.grad[w].abs().sum() > 0, f"gate of option {w} got no gradient"
        assert moe.gate.noise_weight.grad[w].abs().sum() > 0
    for k in range(8):
        assert moe.experts.weight1.grad[k].abs().sum() > 0, f"expert {k} got no gradient"
        assert moe.experts.weight2.grad[k].abs().sum() > 0
    # per-option gates: their gradients differ (each gate sees its own option's samples)
    assert not torch.allclose(moe.gate.weight.grad[0], moe.gate.weight.grad[1])


def test_actor_from_batched_env_specs_has_unbatched_bounds():
    obs = Composite(observation=Unbounded(shape=(2, 5)), shape=(2,))
    actor = make_intra_option_actor(
        obs, Bounded(-1.0, 1.0, shape=(2, 1)), 3, num_cells=8, num_experts=4
    )
    assert actor.observation_dim == 5
    assert actor(_td(7, 3))["action"].shape == (7, 1)


@pytest.mark.parametrize(
    "args, kwargs, error, match",
    [
        ((5, ACTION, 0), {}, ValueError, "num_options must be an int >= 1"),
        ((5, Unbounded(shape=(2,)), 4), {}, TypeError, "action_spec must be a Bounded"),
        (
            (Composite(obs=Unbounded(shape=(5,))), ACTION, 4),
            {},
            KeyError,
            "'observation' not found",
        ),
        (
            (5, ACTION, 4),
            {"backbone": "lstm"},
            ValueError,
            "backbone must be 'moe' or 'per_option'",
        ),
        ((5, ACTION, 4), {"k": 9, "num_experts": 8}, ValueError, "k must be"),
        (
            (5, ACTION, 4),
            {"observation_features": 6},
            ValueError,
            r"observation_features must be None or an integer in \[1, 5\]",
        ),
        ((5, ACTION, 4), {"observation_features": 0}, ValueError, "observation_features"),
    ],
)
def test_bad_input_raises_naming_the_parameter(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        make_intra_option_actor(*args, **kwargs)


def test_actor_is_stock_probabilistic_actor_with_tanh_normal():
    actor = make_intra_option_actor(5, ACTION, 4, num_experts=8, num_cells=16)
    assert type(actor) is ProbabilisticActor and type(actor.module[0]) is TensorDictModule
    dist = actor.get_dist(actor.module[0](_td(16)))
    assert isinstance(dist, TanhNormal)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(_td(16))
    # the deterministic action is the squashed mean scaled to the bounds [-2, 2]
    torch.testing.assert_close(td["action"], 2.0 * torch.tanh(td["loc"]))


def test_tensordict_out_call_goes_through_probabilistic_actor():
    actor = make_intra_option_actor(5, ACTION, 4, num_experts=8, num_cells=16)
    out = TensorDict(batch_size=[8])
    result = actor(_td(8), tensordict_out=out)
    assert result is out and {"action", "action_log_prob"} <= set(out.keys())


@pytest.mark.parametrize("backbone", ["moe", "per_option"])
def test_observation_features_reads_only_the_leading_features(backbone):
    """``observation_features=3`` of a 5-wide observation: the trailing features (a transition
    context) change nothing, the leading ones do, and only the read width has weights."""
    torch.manual_seed(0)
    actor = make_intra_option_actor(
        5, ACTION, 4, backbone=backbone, num_cells=16, observation_features=3
    )
    assert isinstance(actor.module[0].module, LeadingFeatures)
    assert actor.observation_dim == 5  # what it reads from the tensordict
    actor.eval()  # no gate noise
    td = _td(b=8)
    other_tail = td.clone()
    other_tail["observation"][:, 3:] = torch.randn(8, 2) * 10
    other_head = td.clone()
    other_head["observation"][:, :3] += 1.0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(td)["action"]
        assert torch.equal(actor(other_tail)["action"], action)
        assert not torch.allclose(actor(other_head)["action"], action)
    first = next(p for p in actor.parameters() if p.dim() >= 2)
    assert 3 in first.shape and 5 not in first.shape


def test_leading_features_refuses_a_narrower_input():
    net = LeadingFeatures(torch.nn.Linear(4, 1), 4)
    with pytest.raises(ValueError, match="reads the first 4 features, but its input has 3"):
        net(torch.randn(2, 3))
    with pytest.raises(ValueError, match="num_features must be an integer >= 1"):
        LeadingFeatures(torch.nn.Linear(4, 1), 0)
