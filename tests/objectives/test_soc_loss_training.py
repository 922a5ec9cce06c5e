"""SoftOptionCriticLoss as a training signal: gradients reach every network, the one-option
case is SAC with a state-value function, MoE heads and shared expert banks, a small learning run."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from tests.objectives.soc_nets import (
    CatLinear,
    make_batch,
    make_loss,
    make_nets,
)
from torchrl_options.modules import MixtureOfExperts, moe_balancing_loss
from torchrl_options.modules.option_networks import OptionMoE
from torchrl_options.modules.option_policy import make_option_agent
from torchrl_options.objectives import SoftOptionCriticLoss
from torchrl_options.objectives._functional import rsample_with_log_prob

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def _total(out: TensorDict) -> torch.Tensor:
    return sum(value for key, value in out.items() if key.startswith("loss_"))


def _assert_every_parameter_has_a_nonzero_gradient(loss: SoftOptionCriticLoss) -> None:
    names = [name for name, _ in loss.named_parameters()]
    assert any(n.startswith("actor_network_params") for n in names)
    assert any(n.startswith("termination_network_params") for n in names)
    for name, param in loss.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
        if name.startswith(("intra_", "inter_")):  # every member of each ensemble
            assert (param.grad.flatten(1).abs().sum(1) > 0).all(), name


def test_every_parameter_of_every_dense_network_gets_a_nonzero_gradient():
    loss = make_loss(hidden=8, fixed_alpha=False)
    _total(loss(make_batch(batch=16))).backward()
    _assert_every_parameter_has_a_nonzero_gradient(loss)


def test_every_parameter_gets_a_gradient_with_moe_heads_and_balancing_loss_is_added():
    agent = make_option_agent(
        3, Bounded(-1.0, 1.0, shape=(1,)), 2, actor_backbone="moe", critic_backbone="moe",
        termination_backbone="moe", num_experts=4, k=2, num_cells=16,
    )  # fmt: skip
    loss = SoftOptionCriticLoss(
        agent.actor, agent.intra_option_critic, agent.option_value_critic, agent.termination,
        num_options=2, epsilon=agent.selector, balancing_coef=0.5, fixed_alpha=False,
    )  # fmt: skip
    out = loss(make_batch(batch=64, n_obs=3))
    expected = 0.5 * (moe_balancing_loss(agent.actor) + moe_balancing_loss(agent.termination))
    assert out["loss_balancing"] > 0
    torch.testing.assert_close(out["loss_balancing"], expected)
    _total(out).backward()
    _assert_every_parameter_has_a_nonzero_gradient(loss)


def test_dense_networks_have_zero_balancing_loss():
    assert make_loss()(make_batch())["loss_balancing"].item() == 0.0


def test_noisy_moe_critics_switch_vmap_to_different_randomness():
    actor, _, inter, termination = make_nets(n_obs=3)
    noisy_moe = OptionMoE(4, 1, 2, num_experts=4, k=2, num_cells=8, noisy_gating=True)
    assert isinstance(noisy_moe.moe, MixtureOfExperts)
    noisy_intra = TensorDictModule(
        _CatMoE(noisy_moe), ["observation", "action"], ["intra_option_value"]
    )
    loss = SoftOptionCriticLoss(actor, noisy_intra, inter, termination, num_options=2)
    assert loss.vmap_randomness == "different"
    assert make_loss().vmap_randomness == "error"
    _total(loss(make_batch(batch=8, n_obs=3))).backward()  # runs with noise inside vmap


class _CatMoE(nn.Module):
    def __init__(self, moe: OptionMoE) -> None:
        super().__init__()
        self.moe = moe

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.moe(torch.cat([obs, act], -1)).squeeze(-1)


class _SharedTrunkHead(nn.Module):
    """Actor head and inter critic reading the same trunk (the modular variant's shared bank)."""

    def __init__(self, trunk: nn.Module, out: int) -> None:
        super().__init__()
        self.trunk, self.out = trunk, nn.Linear(4, out)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.trunk(obs)))


@pytest.mark.parametrize("separate_losses", [True, False])
def test_shared_trunk_is_live_in_the_critic_and_trained_by_it_unless_separate_losses(
    separate_losses,
):
    actor, intra, _, termination = make_nets()
    # Linear(2, 2) of the actor, reused as a shared trunk of the inter critic
    trunk = actor.module[0].module.loc
    inter = TensorDictModule(
        _SharedTrunkHead(nn.Linear(2, 4), 2), ["observation"], ["option_value"]
    )
    inter.module.trunk = nn.Sequential(trunk, nn.Linear(2, 4))
    loss = SoftOptionCriticLoss(
        actor, intra, inter, termination, num_options=2, separate_losses=separate_losses
    )
    assert actor.module[0].module.loc is trunk and trunk.weight is loss.actor_network_params.get(
        ("module", "0", "module", "loc", "weight")
    )
    critic_entry = loss.inter_qvalue_network_params.get(("module", "trunk", "0", "weight"))
    assert not isinstance(critic_entry, nn.Parameter)  # never a copy the loss would train
    assert critic_entry.data_ptr() == trunk.weight.data_ptr()  # both members read the live tensor
    loss(make_batch())["loss_inter_qvalue"].backward()
    if separate_losses:
        assert trunk.weight.grad is None  # the critic loss never reaches the actor's trunk
    else:
        assert trunk.weight.grad is not None and trunk.weight.grad.abs().sum() > 0
    # its own layer is trained by the critic loss in both settings
    own = loss.inter_qvalue_network_params.get(("module", "trunk", "1", "weight"))
    assert own.grad is not None and own.grad[0].abs().sum() > 0


def test_one_option_with_certain_termination_is_sac_with_a_state_value_function():
    class AlwaysTerminate(nn.Module):
        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.ones(*obs.shape[:-1], 1)

    actor = make_nets(n_opt=1)[0]
    intra = TensorDictModule(CatLinear(3, 1), ["observation", "action"], ["intra_option_value"])
    value = TensorDictModule(nn.Linear(2, 1), ["observation"], ["option_value"])
    beta = TensorDictModule(AlwaysTerminate(), ["observation"], ["termination_prob"])
    loss = SoftOptionCriticLoss(
        actor, intra, value, beta, num_options=1, alpha_init=0.3, fixed_alpha=True, epsilon=0.4
    )
    loss.make_value_estimator(gamma=0.8)
    data = make_batch(batch=6, n_opt=1)
    data["next", "terminated"][2] = True
    torch.manual_seed(0)
    out = loss(data)

    # SAC-V (Haarnoja et al. 2018, v1) with twin Q and twin V, the V target from the target Qs
    # (as TorchRL's SACLoss v1): V_i(s) -> min_j Qbar_j(s, a~) - alpha log pi(a~|s);
    # Q_i(s, a) -> r + gamma (1 - terminated) min_j Vbar_j(s'); actor: alpha log pi - min_j Q_j(s, a~).
    def q(params, s, a):
        w, b = params.get(("module", "net", "weight")), params.get(("module", "net", "bias"))
        return (torch.einsum("bi,joi->jbo", torch.cat([s, a], -1), w) + b[:, None]).squeeze(-1)

    def v(params, s):
        w, b = params.get(("module", "weight")), params.get(("module", "bias"))
        return (torch.einsum("bi,joi->jbo", s, w) + b[:, None]).squeeze(-1)

    torch.manual_seed(0)
    a, log_prob = rsample_with_log_prob(actor.get_dist(data.select("observation", "option")))
    s, s_next = data["observation"], data["next", "observation"]
    with torch.no_grad():
        v_target = q(loss.target_intra_qvalue_network_params, s, a).min(0).values - 0.3 * log_prob
        v_next = v(loss.target_inter_qvalue_network_params, s_next).min(0).values
        q_target = (
            data["next", "reward"].squeeze(-1)
            + 0.8 * (~data["next", "terminated"]).squeeze(-1) * v_next
        )
    v_loss = 0.5 * (v(loss.inter_qvalue_network_params, s) - v_target).pow(2).sum(0).mean()
    q_loss = (
        0.5
        * (q(loss.intra_qvalue_network_params, s, data["action"]) - q_target).pow(2).sum(0).mean()
    )
    actor_loss = (0.3 * log_prob - q(loss.intra_qvalue_network_params, s, a).min(0).values).mean()
    torch.testing.assert_close(out["loss_inter_qvalue"], v_loss)
    torch.testing.assert_close(out["loss_intra_qvalue"], q_loss)
    torch.testing.assert_close(out["loss_actor"], actor_loss)
    # one option: Q_psi(s', w) = V_psi(s'), the termination loss is beta * xi and has no gradient
    torch.testing.assert_close(out["loss_termination"], torch.tensor(0.01 * 5 / 6))


def _fit(gamma: float, terminated: bool, steps: int, hidden: int = 16):
    torch.manual_seed(0)
    loss = make_loss(hidden=hidden, alpha_init=1e-3, epsilon=0.1)
    loss.make_value_estimator(gamma=gamma)
    updater = SoftUpdate(loss, tau=0.1)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    data = make_batch(batch=64, seed=3)
    data["next", "reward"] = torch.ones(64, 1)
    data["next", "terminated"] = torch.full((64, 1), terminated)
    data["next", "done"] = data["next", "terminated"].clone()
    history = []
    for _ in range(steps):
        out = loss(data)
        optim.zero_grad()
        _total(out).backward()
        optim.step()
        updater.step()
        history.append(out.detach())
    return loss, data, history


def test_smoke_learning_intra_and_inter_critics_fit_a_one_step_return():
    loss, data, history = _fit(gamma=0.9, terminated=True, steps=250)
    assert history[-1]["loss_intra_qvalue"] < 0.02 * history[0]["loss_intra_qvalue"]
    assert history[-1]["loss_inter_qvalue"] < 0.1 * history[0]["loss_inter_qvalue"]
    assert abs(history[-1]["intra_option_value_mean"].item() - 1.0) < 0.05  # Q_phi = r = 1
    assert abs(history[-1]["option_value_mean"].item() - 1.0) < 0.1  # Q_psi = Q_phi - alpha log pi


def test_smoke_learning_bootstraps_through_options_to_the_discounted_return():
    _, _, history = _fit(gamma=0.5, terminated=False, steps=400)
    # constant reward 1, no termination: every option is worth 1 / (1 - gamma) = 2
    assert abs(history[-1]["intra_option_value_mean"].item() - 2.0) < 0.15
    assert abs(history[-1]["option_value_mean"].item() - 2.0) < 0.15
