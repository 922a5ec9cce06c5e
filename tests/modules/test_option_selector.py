"""OptionSelector: call-and-return epsilon-greedy option selection, hand-computed cases."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule

from torchrl_options.modules import OptionSelector
from torchrl_options.modules.option_selector import epsilon_greedy_probs


def _td(q, beta, prev, is_init):
    n = len(prev)
    return TensorDict(
        option_value=torch.as_tensor(q, dtype=torch.float32),
        termination_prob=torch.as_tensor(beta, dtype=torch.float32),
        option=torch.as_tensor(prev),
        is_init=torch.as_tensor(is_init).reshape(n, 1),
        batch_size=[n],
    )


Q = [[0.0, 1.0, 0.5], [0.0, 1.0, 0.5], [2.0, 1.0, 0.5], [0.0, 0.0, 3.0]]


def test_keeps_previous_option_unless_terminated_or_init():
    # row 0: beta_prev = 0 -> keep 2; row 1: beta_prev = 1 -> greedy 1;
    # row 2: beta_prev = 0 but is_init -> greedy 0; row 3: beta of *previous* option (1) is 1 -> greedy 2
    beta = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
    out = OptionSelector(3, eps_init=0.0, eps_end=0.0)(_td(Q, beta, [2, 2, 2, 1], [0, 0, 1, 0]))
    assert out["option"].tolist() == [2, 1, 0, 2]
    assert out["option_terminated"].tolist() == [False, True, False, True]
    assert out["option"].dtype == torch.int64


def test_eps_one_draws_uniform_options_on_reselection():
    n, b = 4, 4000
    td = TensorDict(
        option_value=torch.tensor([0.0, 0.0, 5.0, 0.0]).expand(b, n),
        termination_prob=torch.ones(b, n),
        option=torch.zeros(b, dtype=torch.long),
        is_init=torch.zeros(b, 1, dtype=torch.bool),
        batch_size=[b],
    )
    option = OptionSelector(n, eps_init=1.0, eps_end=1.0)(td)["option"]
    freq = torch.bincount(option, minlength=n).float() / b
    torch.testing.assert_close(freq, torch.full((n,), 0.25), atol=0.03, rtol=0)


def test_termination_sampled_with_probability_beta_of_previous_option():
    b = 4000
    td = TensorDict(
        option_value=torch.zeros(b, 2),
        termination_prob=torch.tensor([0.3, 0.9]).expand(b, 2),
        option=torch.zeros(b, dtype=torch.long),
        is_init=torch.zeros(b, 1, dtype=torch.bool),
        batch_size=[b],
    )
    rate = OptionSelector(2, eps_init=0.0, eps_end=0.0)(td)["option_terminated"].float().mean()
    assert abs(float(rate) - 0.3) < 0.03


def test_deterministic_mode_greedy_and_terminates_above_half():
    beta = [[0.0, 0.0, 0.6], [0.0, 0.0, 0.4], [0.0, 0.0, 0.4], [0.0, 0.9, 0.0]]
    selector = OptionSelector(3, eps_init=1.0, eps_end=1.0)  # eps ignored when deterministic
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = selector(_td(Q, beta, [2, 2, 2, 1], [0, 0, 1, 0]))
    assert out["option"].tolist() == [1, 2, 0, 2]
    assert out["option_terminated"].tolist() == [True, False, False, True]


def test_eps_annealing_matches_egreedy_module_schedule():
    selector = OptionSelector(3, eps_init=1.0, eps_end=0.1, annealing_num_steps=10)
    reference = EGreedyModule(selector.spec, eps_init=1.0, eps_end=0.1, annealing_num_steps=10)
    assert isinstance(selector, EGreedyModule)
    for frames in (1, 4, 3):
        selector.step(frames)
        reference.step(frames)
        torch.testing.assert_close(selector.eps, reference.eps)
    assert float(selector.eps) == pytest.approx(1.0 - 8 * 0.09)
    selector.step(100)
    assert float(selector.eps) == pytest.approx(0.1)
    eps = selector.eps
    selector.step(1)
    assert selector.eps is eps  # the live buffer the loss reads


def test_reset_eps_restarts_the_annealing_in_the_live_buffer():
    selector = OptionSelector(3, eps_init=0.5, eps_end=0.05, annealing_num_steps=10)
    selector.step(100)
    assert float(selector.eps) == pytest.approx(0.05)
    eps = selector.eps
    selector.reset_eps()
    assert selector.eps is eps and float(eps) == pytest.approx(0.5)  # the loss reads this buffer
    selector.step(4)
    assert float(selector.eps) == pytest.approx(0.5 - 4 * 0.045)  # the schedule from the start
    assert selector.eps_init.item() == pytest.approx(0.5)  # the start itself is untouched


def test_epsilon_greedy_probs_hand_computed():
    probs = epsilon_greedy_probs(torch.tensor([[1.0, 3.0, 2.0, 0.0], [5.0, 0.0, 0.0, 0.0]]), 0.2)
    expected = torch.tensor([[0.05, 0.85, 0.05, 0.05], [0.85, 0.05, 0.05, 0.05]])
    torch.testing.assert_close(probs, expected)
    selector = OptionSelector(4, eps_init=0.2, eps_end=0.2)
    torch.testing.assert_close(
        selector.option_probs(torch.tensor([[1.0, 3.0, 2.0, 0.0]])), expected[:1]
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_options": 0}, "num_options must be an int >= 1"),
        ({"num_options": 3, "eps_init": 1.5}, r"eps_init must be a float in \[0, 1\]"),
        (
            {"num_options": 3, "eps_init": 0.5, "eps_end": -0.1},
            r"eps_end must be a float in \[0, 1\]",
        ),
        ({"num_options": 3, "eps_init": 0.1, "eps_end": 0.5}, "eps_end must be <= eps_init"),
        ({"num_options": 3, "annealing_num_steps": 0}, "annealing_num_steps must be an int >= 1"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OptionSelector(**kwargs)


def test_missing_keys_and_mismatched_widths_raise():
    selector = OptionSelector(3)
    td = _td(Q, [[0.0] * 3] * 4, [0, 0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(KeyError, match="make_option_primer"):
        selector(td.exclude("option"))
    with pytest.raises(KeyError, match="InitTracker"):
        selector(td.exclude("is_init"))
    with pytest.raises(ValueError, match="num_options=2"):
        OptionSelector(2)(td)


def test_select_on_tensors_casts_and_squeezes_like_forward():
    # select() is forward's tensor-level core: int32 options and [B, 1] int flags are accepted.
    beta = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
    selector = OptionSelector(3, eps_init=0.0, eps_end=0.0)
    option, terminated = selector.select(
        torch.tensor(Q),
        torch.tensor(beta),
        torch.tensor([[2], [2], [2], [1]], dtype=torch.int32),
        torch.tensor([[0], [0], [1], [0]], dtype=torch.uint8),
    )
    assert option.tolist() == [2, 1, 0, 2] and option.dtype == torch.int64
    assert terminated.tolist() == [False, True, False, True] and terminated.dtype == torch.bool


def test_single_env_step_has_scalar_option():
    # batch_size [] (one env, no SerialEnv): option and option_terminated are 0-dim.
    td = TensorDict(
        option_value=torch.tensor([0.0, 2.0]),
        termination_prob=torch.tensor([1.0, 1.0]),
        option=torch.tensor(0),
        is_init=torch.tensor([False]),
        batch_size=[],
    )
    out = OptionSelector(2, eps_init=0.0, eps_end=0.0)(td)
    assert out["option"].shape == () and int(out["option"]) == 1
    assert out["option_terminated"].shape == () and bool(out["option_terminated"])
