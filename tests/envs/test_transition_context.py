"""TransitionContext: the previous observation, action and reward appended to the observation."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    InitTracker,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from torchrl_options.envs import TransitionContext

OBS, ACT, REW = 5, 1, 1  # cartpole: position (3) + velocity (2), one motor, one reward


def _env(max_steps: int | None = None) -> TransformedEnv:
    base = DMControlEnv("cartpole", "balance")
    env = TransformedEnv(
        base,
        Compose(
            CatTensors(["position", "velocity"], "observation"),
            DoubleToFloat(),
            InitTracker(),
            StepCounter(max_steps=max_steps),
            TransitionContext(),
        ),
    )
    env.set_seed(0)
    return env


def test_spec_and_check_env_specs():
    env = _env()
    spec = env.observation_spec["observation"]
    assert spec.shape == torch.Size([2 * OBS + ACT + REW])
    assert spec.dtype == torch.float32
    check_env_specs(env, seed=0)


def test_each_step_carries_the_previous_transition():
    env = _env()
    td = env.rollout(6)
    obs, nxt = td["observation"], td["next", "observation"]
    # at reset: the raw observation, then zeros
    assert torch.count_nonzero(obs[0, OBS:]) == 0
    # after step t: [o_{t+1}, o_t, a_t, r_t]
    torch.testing.assert_close(nxt[:, OBS : 2 * OBS], obs[:, :OBS])
    torch.testing.assert_close(nxt[:, 2 * OBS : 2 * OBS + ACT], td["action"].float())
    torch.testing.assert_close(nxt[:, 2 * OBS + ACT :], td["next", "reward"].float())
    # the carried observation is the next one (step_mdp moves it to the root)
    torch.testing.assert_close(obs[1:], nxt[:-1])


def test_the_context_is_zero_again_after_each_reset():
    env = _env(max_steps=3)
    td = env.rollout(7, break_when_any_done=False)
    first_steps = td["is_init"].squeeze(-1)
    assert first_steps.tolist() == [True, False, False, True, False, False, True]
    assert torch.count_nonzero(td["observation"][first_steps][:, OBS:]) == 0
    assert torch.count_nonzero(td["observation"][~first_steps][:, OBS:]) > 0


def test_partial_reset_of_a_batched_env_keeps_the_running_context():
    env = TransformedEnv(
        SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")),
        Compose(
            CatTensors(["position", "velocity"], "observation"),
            DoubleToFloat(),
            TransitionContext(),
        ),
    )
    env.set_seed(0)
    td = env.reset()
    td = env.step_and_maybe_reset(env.rand_action(td))[1]
    running = td["observation"].clone()
    assert torch.count_nonzero(running[:, OBS:]) > 0
    td["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(td)
    assert torch.count_nonzero(out["observation"][0, OBS:]) == 0
    torch.testing.assert_close(out["observation"][1], running[1])
    env.close()


def test_rejects_an_observation_that_is_not_a_float_vector():
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance"), Compose(InitTracker(), TransitionContext("is_init"))
    )
    with pytest.raises(ValueError, match="'is_init' to be one unbounded float vector"):
        env.observation_spec  # noqa: B018 (the spec is built, and checked, on access)


def test_forward_outside_an_env_says_why():
    with pytest.raises(NotImplementedError, match="inside a TransformedEnv"):
        TransitionContext()(torch.zeros(()))  # type: ignore[arg-type]


def _mode_accuracy(transition_context: bool, modes, steps: int = 1500) -> float:
    """Held-out accuracy of a small classifier that tells the hidden mode from one observation
    of random-action rollouts in both modes (half the data each)."""
    from torchrl_options.envs import make_hidden_mode_env

    train, test = [], []
    for mode in range(len(modes)):
        env = make_hidden_mode_env(
            modes,
            schedule=[(mode, steps)],
            transition_context=transition_context,
            max_episode_steps=50,
            seed=mode,
        )
        td = env.rollout(steps, break_when_any_done=False)
        keep = ~td["is_init"].squeeze(-1)  # the first step of an episode has no transition yet
        x, y = td["observation"][keep], td["mode"][keep]
        split = len(x) * 3 // 4  # later episodes held out: no state of theirs is trained on
        train.append((x[:split], y[:split]))
        test.append((x[split:], y[split:]))
    x, y = (torch.cat(parts) for parts in zip(*train))
    x_test, y_test = (torch.cat(parts) for parts in zip(*test))
    mean, std = x.mean(0), x.std(0) + 1e-6
    x, x_test = (x - mean) / std, (x_test - mean) / std
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[-1], 64), torch.nn.Tanh(), torch.nn.Linear(64, 2)
    )
    optim = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(600):
        optim.zero_grad()
        torch.nn.functional.cross_entropy(net(x), y).backward()
        optim.step()
    with torch.no_grad():
        return float((net(x_test).argmax(-1) == y_test).float().mean())


@pytest.mark.parametrize(
    "modes",
    [
        # conflicting dynamics: the motor reversed
        ["cartpole-balance", {"base": "cartpole-balance", "actuator_gear_scale": -1.0}],
        # conflicting rewards: the cart rewarded at x = -0.5, then at x = +0.5
        ["cartpole-park_left", "cartpole-park_right"],
    ],
    ids=["reversed_actuator", "left_right"],
)
def test_the_mode_is_hidden_in_the_observation_and_told_by_the_transition(modes):
    # the reason for the transform: from the state alone the two modes look alike (chance),
    # one transition tells them apart
    assert _mode_accuracy(False, modes) < 0.65
    assert _mode_accuracy(True, modes) > 0.8
