"""SoftOptionCriticLoss: every target and loss against its formula on a tiny hand-set case.

2 options, 2-d observations, 1-d actions, linear critics with weights written by the test,
so each of eqs. 14-17 is recomputed here from the weights (DESIGN.md §4).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from tests.objectives.soc_nets import make_batch, make_loss, set_linear, set_linear_members
from torchrl_options.objectives._functional import rsample_with_log_prob

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

INTRA, INTER, TERM = ("module", "net"), ("module", "0"), ("module", "0")
ALPHA, GAMMA = 0.2, 0.9

# Two members of each ensemble (online) and their targets, all different on purpose.
INTRA_W = [[[1.0, -0.5, 2.0], [0.3, 0.8, -1.0]], [[0.5, 0.5, 1.5], [-0.2, 1.0, -0.5]]]
INTRA_B = [[0.1, -0.2], [0.0, 0.3]]
INTRA_TW = [[[0.9, -0.4, 1.8], [0.2, 0.7, -0.8]], [[0.6, 0.4, 1.2], [-0.1, 0.9, -0.6]]]
INTRA_TB = [[0.2, -0.1], [-0.1, 0.2]]
INTER_W = [[[1.0, 0.5], [-0.5, 1.0]], [[0.8, 0.2], [-0.3, 1.2]]]
INTER_B = [[0.5, -0.5], [0.4, -0.2]]
INTER_TW = [[[0.7, 0.6], [-0.4, 0.9]], [[1.1, 0.1], [-0.6, 1.3]]]
INTER_TB = [[0.3, -0.4], [0.6, -0.1]]
TERM_W, TERM_B = [[1.5, -1.0], [-0.5, 2.0]], [0.2, -0.3]


def _linear(x: torch.Tensor, w, b) -> torch.Tensor:
    return x @ torch.tensor(w).T + torch.tensor(b)


def _pick(values: torch.Tensor, option: torch.Tensor) -> torch.Tensor:
    return values.gather(-1, option.unsqueeze(-1)).squeeze(-1)


@pytest.fixture
def case():
    loss = make_loss(epsilon=0.3, termination_reg=0.05, alpha_init=ALPHA)
    loss.make_value_estimator(gamma=GAMMA)
    set_linear_members(loss.intra_qvalue_network_params, INTRA, INTRA_W, INTRA_B)
    set_linear_members(loss.target_intra_qvalue_network_params, INTRA, INTRA_TW, INTRA_TB)
    set_linear_members(loss.inter_qvalue_network_params, INTER, INTER_W, INTER_B)
    set_linear_members(loss.target_inter_qvalue_network_params, INTER, INTER_TW, INTER_TB)
    set_linear(loss.termination_network_params, TERM, TERM_W, TERM_B)
    return loss, make_batch(batch=4)


def _sample(loss, data, seed):
    """The loss's own reparametrised draw, reproduced from the same seed (the only random op)."""
    torch.manual_seed(seed)
    dist = loss.actor_network.get_dist(data.select("observation", "option"))
    return rsample_with_log_prob(dist)


def test_log_prob_of_the_sample_is_the_squashed_gaussian_density(case):
    loss, data = case
    torch.manual_seed(3)
    out = loss(data)
    action, log_prob = _sample(loss, data, 3)
    loc_scale = loss.actor_network.module[0](data.select("observation", "option").clone())
    loc, scale = loc_scale["loc"], loc_scale["scale"]
    pre = torch.atanh(action)
    by_hand = (
        torch.distributions.Normal(loc, scale).log_prob(pre) - torch.log1p(-action.pow(2))
    ).sum(-1)
    torch.testing.assert_close(log_prob, by_hand, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["entropy"], -by_hand.mean(), atol=1e-4, rtol=1e-4)


def test_inter_q_target_is_eq14_and_each_inter_critic_regresses_its_own_output(case):
    loss, data = case
    torch.manual_seed(5)
    out = loss(data)
    action, log_prob = _sample(loss, data, 5)
    s, w = data["observation"], data["option"]
    sa = torch.cat([s, action], -1)
    target_q = (
        torch.stack([_pick(_linear(sa, INTRA_TW[j], INTRA_TB[j]), w) for j in range(2)])
        .min(0)
        .values
    )
    inter_target = target_q - ALPHA * log_prob  # eq. 14 with the TARGET intra critics
    preds = [_pick(_linear(s, INTER_W[i], INTER_B[i]), w) for i in range(2)]
    by_hand = sum(0.5 * (p - inter_target).pow(2) for p in preds).mean()
    torch.testing.assert_close(out["loss_inter_qvalue"], by_hand)


def test_actor_loss_is_eq16_with_online_intra_critics(case):
    loss, data = case
    torch.manual_seed(7)
    out = loss(data)
    action, log_prob = _sample(loss, data, 7)
    sa = torch.cat([data["observation"], action], -1)
    online_q = torch.stack(
        [_pick(_linear(sa, INTRA_W[j], INTRA_B[j]), data["option"]) for j in range(2)]
    )
    by_hand = (ALPHA * log_prob - online_q.min(0).values).mean()
    torch.testing.assert_close(out["loss_actor"], by_hand)


def _intra_target_by_hand(data, epsilon):
    s_next, w = data["next", "observation"], data["option"]
    q_next = (
        torch.stack([_linear(s_next, INTER_TW[j], INTER_TB[j]) for j in range(2)]).min(0).values
    )
    beta = _pick(torch.sigmoid(_linear(s_next, TERM_W, TERM_B)), w)  # beta_w(s'), current net
    # pi_Omega is the selector's: greedy on the online first inter-critic Q_psi_1 (eq. 15)
    q_selector = _linear(s_next, INTER_W[0], INTER_B[0])
    probs = torch.full_like(q_next, epsilon / 2)
    probs.scatter_add_(
        -1, q_selector.argmax(-1, keepdim=True), torch.full_like(q_next[:, :1], 1 - epsilon)
    )
    u = (1 - beta) * _pick(q_next, w) + beta * (probs * q_next).sum(-1)
    not_terminated = (~data["next", "terminated"]).float().squeeze(-1)
    return data["next", "reward"].squeeze(-1) + GAMMA * not_terminated * u, q_next, beta


def _intra_loss(data, target):
    sa = torch.cat([data["observation"], data["action"]], -1)
    preds = [_pick(_linear(sa, INTRA_W[i], INTRA_B[i]), data["option"]) for i in range(2)]
    return sum(0.5 * (p - target).pow(2) for p in preds).mean()


def test_intra_q_target_is_eq15_with_exact_epsilon_greedy_expectation(case):
    loss, data = case
    target, _, beta = _intra_target_by_hand(data, 0.3)
    assert ((beta > 0.05) & (beta < 0.95)).all()  # both branches of eq. 15 matter
    torch.testing.assert_close(loss(data)["loss_intra_qvalue"], _intra_loss(data, target))


def test_pi_omega_in_eq15_is_greedy_on_the_online_critic_the_selector_uses(case):
    loss, data = case
    # s' where the online Q_psi_1 and the target min bar Q_psi disagree on the best option
    data["next", "observation"] = torch.tensor([[1.0, 0.0], [0.0, 1.5], [-1.0, 0.0], [2.0, 2.0]])
    s_next = data["next", "observation"]
    q_selector = _linear(s_next, INTER_W[0], INTER_B[0])
    q_target = (
        torch.stack([_linear(s_next, INTER_TW[j], INTER_TB[j]) for j in range(2)]).min(0).values
    )
    disagree = q_selector.argmax(-1) != q_target.argmax(-1)
    assert disagree.any() and not disagree.all()
    # at s' = (0, 1.5): Q_psi_1 = (1.25, 1.0) picks option 0, bar Q_psi = (0.75, 0.95) option 1
    torch.testing.assert_close(q_selector[1], torch.tensor([1.25, 1.0]))
    torch.testing.assert_close(q_target[1], torch.tensor([0.75, 0.95]))
    loss.epsilon = 0.0
    target, q_next, beta = _intra_target_by_hand(data, 0.0)
    w = data["option"]
    explicit = data["next", "reward"].squeeze(-1) + GAMMA * (
        (1 - beta) * _pick(q_next, w) + beta * _pick(q_next, q_selector.argmax(-1))
    )
    torch.testing.assert_close(target, explicit)
    torch.testing.assert_close(loss(data)["loss_intra_qvalue"], _intra_loss(data, explicit))
    # the argmax of the target critics (the old rule) gives another loss on this case
    wrong = data["next", "reward"].squeeze(-1) + GAMMA * (
        (1 - beta) * _pick(q_next, w) + beta * q_next.max(-1).values
    )
    assert not torch.allclose(_intra_loss(data, wrong), _intra_loss(data, explicit))


@pytest.mark.parametrize("epsilon", [0.0, 1.0])
def test_epsilon_zero_backs_up_greedy_value_and_one_the_uniform_mean(case, epsilon):
    loss, data = case
    loss.epsilon = epsilon
    target, q_next, beta = _intra_target_by_hand(data, epsilon)
    q_selector = _linear(data["next", "observation"], INTER_W[0], INTER_B[0])
    greedy = _pick(q_next, q_selector.argmax(-1))  # pi_Omega greedy on the online Q_psi_1
    switch = greedy if epsilon == 0.0 else q_next.mean(-1)
    explicit = data["next", "reward"].squeeze(-1) + GAMMA * (
        (1 - beta) * _pick(q_next, data["option"]) + beta * switch
    )
    torch.testing.assert_close(target, explicit)
    torch.testing.assert_close(loss(data)["loss_intra_qvalue"], _intra_loss(data, explicit))


def test_terminated_cuts_the_bootstrap_and_truncation_does_not(case):
    loss, data = case
    data["next", "terminated"] = torch.tensor([[True], [False], [True], [False]])
    data["next", "done"] = torch.tensor([[True], [True], [True], [False]])  # row 1 truncated only
    target, _, _ = _intra_target_by_hand(data, 0.3)
    torch.testing.assert_close(target[[0, 2]], data["next", "reward"].squeeze(-1)[[0, 2]])
    assert (target[1] - data["next", "reward"][1, 0]).abs() > 1e-3
    torch.testing.assert_close(loss(data)["loss_intra_qvalue"], _intra_loss(data, target))


def test_termination_loss_is_eq17_at_next_state_and_stored_option(case):
    loss, data = case
    out = loss(data)
    s, s_next, w = data["observation"], data["next", "observation"], data["option"]

    def by_hand(state):
        q = (
            torch.stack([_linear(state, INTER_W[j], INTER_B[j]) for j in range(2)]).min(0).values
        )  # online
        beta = _pick(torch.sigmoid(_linear(state, TERM_W, TERM_B)), w)
        return (beta * (_pick(q, w) - q.max(-1).values + 0.05)).mean()

    torch.testing.assert_close(out["loss_termination"], by_hand(s_next))
    assert (by_hand(s) - by_hand(s_next)).abs() > 1e-3  # (s, w) would have given another value
    beta_next = _pick(torch.sigmoid(_linear(s_next, TERM_W, TERM_B)), w)
    torch.testing.assert_close(out["termination_prob_mean"], beta_next.mean())


def test_termination_loss_is_masked_on_terminal_next_states(case):
    loss, data = case
    full = loss(data)["loss_termination"]
    data["next", "terminated"] = torch.tensor([[True], [False], [False], [False]])
    data["next", "done"] = data["next", "terminated"].clone()
    masked = loss(data)["loss_termination"]
    assert masked.item() != pytest.approx(full.item())


def test_each_intra_critic_gets_the_gradient_of_its_own_residual(case):
    loss, data = case
    target, _, _ = _intra_target_by_hand(data, 0.3)
    loss(data)["loss_intra_qvalue"].backward()
    bias_grad = loss.intra_qvalue_network_params.get(
        (*INTRA, "bias")
    ).grad  # [2 critics, 2 options]
    sa = torch.cat([data["observation"], data["action"]], -1)
    for i in range(2):
        residual = _pick(_linear(sa, INTRA_W[i], INTRA_B[i]), data["option"]) - target
        for option in range(2):
            expected = (residual * (data["option"] == option)).sum() / len(residual)
            torch.testing.assert_close(bias_grad[i, option], expected)


def test_each_inter_critic_gets_the_gradient_of_its_own_residual(case):
    loss, data = case
    torch.manual_seed(11)
    loss(data)["loss_inter_qvalue"].backward()
    action, log_prob = _sample(loss, data, 11)
    sa = torch.cat([data["observation"], action], -1)
    target_q = torch.stack(
        [_pick(_linear(sa, INTRA_TW[j], INTRA_TB[j]), data["option"]) for j in range(2)]
    )
    target = target_q.min(0).values - ALPHA * log_prob
    bias_grad = loss.inter_qvalue_network_params.get((*INTER, "bias")).grad
    for i in range(2):
        residual = (
            _pick(_linear(data["observation"], INTER_W[i], INTER_B[i]), data["option"]) - target
        )
        torch.testing.assert_close(bias_grad[i, 0], (residual * (data["option"] == 0)).sum() / 4)


def test_tuned_alpha_loss_pushes_entropy_to_target_and_auto_target_is_minus_action_dim():
    loss = make_loss(fixed_alpha=False, alpha_init=0.5)
    assert loss.target_entropy.item() == -1.0
    data = make_batch()
    torch.manual_seed(0)
    out = loss(data)
    _, log_prob = _sample(loss, data, 0)
    torch.testing.assert_close(
        out["loss_alpha"], (-torch.log(torch.tensor(0.5)) * (log_prob + -1.0)).mean()
    )
    out["loss_alpha"].backward()
    assert loss.log_alpha.grad is not None and loss.log_alpha.grad.item() == pytest.approx(
        -(log_prob - 1).mean().item(), rel=1e-4
    )


def test_epsilon_follows_the_option_selector_schedule_and_can_be_set():
    from torchrl_options.modules.option_selector import OptionSelector

    selector = OptionSelector(2, eps_init=1.0, eps_end=0.0, annealing_num_steps=10)
    loss = make_loss(epsilon=selector)
    assert loss.epsilon.item() == 1.0 and "_epsilon_source" not in dict(loss.named_modules())
    selector.step(5)
    assert loss.epsilon.item() == pytest.approx(0.5)
    assert loss(make_batch())["epsilon"].item() == pytest.approx(0.5)
    loss.epsilon = 0.1
    selector.step(5)
    assert loss.epsilon.item() == pytest.approx(0.1)
    with pytest.raises(ValueError, match="epsilon"):
        loss.epsilon = 1.5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_options": 0}, "num_options"),
        ({"num_qvalue_nets": 0}, "num_qvalue_nets"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"epsilon": object()}, "epsilon"),
        ({"loss_function": "huber"}, "loss_function"),
        ({"reduction": "none"}, "reduction"),
        ({"alpha_init": 0.0}, "alpha_init"),
        ({"target_entropy": "max"}, "target_entropy"),
        ({"balancing_coef": -1.0}, "balancing_coef"),
        ({"termination_reg": -0.01}, r"termination_reg must be a finite float >= 0, got -0\.01"),
        ({"termination_reg": float("nan")}, "termination_reg must be a finite float >= 0"),
    ],
)
def test_bad_constructor_arguments_raise_naming_the_parameter(kwargs, match):
    from tests.objectives.soc_nets import make_nets
    from torchrl_options.objectives import SoftOptionCriticLoss

    kwargs = {"num_options": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        SoftOptionCriticLoss(*make_nets(), **kwargs)


def test_set_keys_renames_inputs_and_unknown_keys_raise():
    loss = make_loss()
    data = make_batch()
    data.rename_key_("option", "skill")
    data.rename_key_(("next", "terminated"), ("next", "end"))
    loss.set_keys(option="skill", terminated="end")
    assert "skill" in loss.in_keys and ("next", "end") in loss.in_keys
    data["option"] = data["skill"]  # the actor's own in_keys are the actor's business
    assert torch.isfinite(loss(data)["loss_intra_qvalue"])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(beta="termination")


@pytest.mark.parametrize("gamma", [1.5, -0.1, float("nan"), "0.9"])
def test_gamma_outside_the_unit_interval_is_refused(gamma):
    loss = make_loss()
    with pytest.raises(ValueError, match=r"gamma must be a float in \[0, 1\], got"):
        loss.make_value_estimator(gamma=gamma)
    loss.make_value_estimator(gamma=1.0)  # the bounds are accepted
    assert loss.value_estimator.gamma == 1.0


@pytest.mark.parametrize(
    "drop",
    [("next", "reward"), "option", "action", "observation", ("next", "observation"), "next"],
)
def test_a_batch_missing_a_key_raises_key_error_naming_it_and_the_in_keys(drop):
    loss = make_loss()
    data = make_batch()
    del data[drop]
    with pytest.raises(KeyError) as info:
        loss(data)
    message = str(info.value)
    missing = [drop] if drop != "next" else [k for k in loss.in_keys if k[0] == "next"]
    assert f"missing {missing}" in message and f"loss.in_keys={loss.in_keys}" in message


def test_terminated_may_be_left_out_where_done_stands_in():
    loss = make_loss()
    data = make_batch()
    del data["next", "terminated"]
    assert torch.isfinite(loss(data)["loss_intra_qvalue"])
    del data["next", "done"]
    with pytest.raises(KeyError, match=r"missing \[\('next', 'done'\), \('next', 'terminated'\)\]"):
        loss(data)


def test_td0_is_the_only_value_estimator():
    from torchrl.objectives.utils import ValueEstimators

    with pytest.raises(NotImplementedError, match="TD0"):
        make_loss().make_value_estimator(ValueEstimators.TDLambda)


def test_passed_inter_critic_stays_live_as_the_first_ensemble_member(case):
    loss, data = case
    module = loss.inter_qvalue_network
    optim = torch.optim.SGD(loss.parameters(), lr=0.5)
    sum(v for k, v in loss(data).items() if k.startswith("loss_")).backward()
    optim.step()
    first = loss.inter_qvalue_network_params.get((*INTER, "weight"))[0].detach()
    assert not torch.allclose(first, torch.tensor(INTER_W[0]))  # it was trained ...
    out = module(TensorDict(observation=data["observation"], batch_size=[4]))["option_value"]
    torch.testing.assert_close(
        out,
        data["observation"] @ first.T
        + loss.inter_qvalue_network_params.get((*INTER, "bias"))[0].detach(),
    )


def test_targets_differ_after_an_optimizer_step_and_move_under_soft_update():
    loss = make_loss(hidden=8)
    updater = SoftUpdate(loss, tau=0.5)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    names = ["intra_qvalue_network", "inter_qvalue_network"]
    before = {n: getattr(loss, f"target_{n}_params").clone() for n in names}
    sum(v for k, v in loss(make_batch()).items() if k.startswith("loss_")).backward()
    optim.step()
    for n in names:
        online, target = getattr(loss, f"{n}_params"), getattr(loss, f"target_{n}_params")
        for key, value in online.items(True, True):
            assert not torch.allclose(value.data, target.get(key)), (n, key)
    updater.step()
    for n in names:
        online, target = getattr(loss, f"{n}_params"), getattr(loss, f"target_{n}_params")
        for key, value in target.items(True, True):
            expected = 0.5 * before[n].get(key) + 0.5 * online.get(key).data
            torch.testing.assert_close(value, expected)


def test_passed_critic_stays_bound_to_member_zero_after_a_dtype_move():
    loss = make_loss().double()
    weight = loss.inter_qvalue_network_params.get((*INTER, "weight"))
    module_weight = loss.inter_qvalue_network.module[0].weight
    assert module_weight.dtype == torch.float64
    assert module_weight.data_ptr() == weight.data[0].data_ptr()


def test_sum_reduction_is_batch_size_times_mean():
    data = make_batch(batch=5)
    loss_mean, loss_sum = make_loss(), make_loss(reduction="sum")
    loss_sum.load_state_dict(loss_mean.state_dict())
    out_mean, out_sum = loss_mean(data.clone()), loss_sum(data.clone())
    for key in ("loss_intra_qvalue", "loss_termination"):
        torch.testing.assert_close(out_sum[key], 5 * out_mean[key])
