"""HiddenModeTransform composed the TorchRL way: appended to a stock DMControlEnv built by the
user, refused with clear errors where it cannot act, inside SerialEnv/ParallelEnv workers."""

import functools

import pytest
import torch
from torchrl.envs import DMControlEnv, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_options.envs import HiddenModeTransform, find_mode_transform, unwrap_env

BALANCE = "cartpole-balance"
LOW_G = {"base": "cartpole-balance", "gravity": [0.0, 0.0, -2.0], "name": "low-g"}
TASKS = [BALANCE, "cartpole-swingup", LOW_G]


def _composed(modes=TASKS, *, task="balance", seed=None, **kwargs):
    """What a TorchRL user writes (module level: picklable for ParallelEnv workers)."""
    env = TransformedEnv(
        DMControlEnv("cartpole", task, frame_skip=2), HiddenModeTransform(modes, **kwargs)
    )
    if seed is not None:
        env.set_seed(seed)
    return env


def test_physics_and_reward_modes_on_a_user_built_env_keep_its_frame_skip():
    base = DMControlEnv("cartpole", "balance", frame_skip=2)
    env = TransformedEnv(base, HiddenModeTransform([LOW_G, "cartpole-balance_left"]))
    env.set_seed(0)
    check_env_specs(env)
    td = env.rollout(6, break_when_any_done=False)
    assert set(td["mode"].tolist()) <= {0, 1} and "mode" not in env.base_env.observation_spec
    assert base._env.physics.data.time == pytest.approx(0.02 * 6)  # frame_skip 2, dt 0.01
    env.fix_mode("low-g")
    env.reset()
    assert base._env.physics.model.opt.gravity[2] == -2.0


def test_task_modes_use_the_base_envs_task_kwargs_such_as_its_time_limit():
    env = TransformedEnv(
        DMControlEnv("cartpole", "balance", time_limit=0.1, frame_skip=2),
        HiddenModeTransform([BALANCE, "cartpole-swingup"]),
    )
    env.fix_mode("cartpole-swingup")
    td = env.rollout(20)
    assert td.shape == (5,) and td["next", "truncated"][-1].all()  # 0.1 s / (2 x 0.01 s)
    assert td["position"][0, 1] < -0.9  # swingup: the pole starts hanging down


def test_the_mode_api_is_reached_from_the_env_and_through_more_layers():
    env = _composed(seed=0)
    # a TransformedEnv over it is flattened by TorchRL (transforms cloned): same switching
    env = TransformedEnv(env, StepCounter(max_steps=3), auto_unwrap=True)
    assert find_mode_transform(env).mode_names == env.mode_names
    env.fix_mode("low-g")
    assert env.rollout(5)["mode"].eq(2).all() and env.fixed_mode == 2
    assert unwrap_env(env)._env.physics.model.opt.gravity[2] == -2.0  # recipes render from it
    state = env.state_dict()  # TorchRL's own checkpointing holds the switching state
    env.fix_mode(None)
    env.load_state_dict(state)
    assert env.fixed_mode == 2


@pytest.mark.parametrize(
    "build, match",
    [
        (
            lambda: _composed(["walker-walk"]),
            r"domain 'walker' but the base env runs 'cartpole-balance'",
        ),
        (lambda: _composed([BALANCE, "cartpole-two_poles"]), "share observation and action specs"),
        (lambda: _composed([{"base": BALANCE, "actuator_gear_scale": [1, 2]}]), "2 values but"),
        (lambda: HiddenModeTransform(TASKS, prior=[0.5, 0.6, 0.0]), "prior must sum to 1"),
        (
            lambda: HiddenModeTransform(TASKS, transition_matrix=[[1, 0, 0]] * 2 + [[0.5] * 3]),
            r"row-stochastic .*row sums",
        ),
        (lambda: HiddenModeTransform([BALANCE, "walker-walk"]), "one dm_control domain"),
    ],
    ids=["other-domain", "obs-spec", "gears", "prior", "matrix", "mixed-domains"],
)
def test_invalid_compositions_are_refused_at_construction(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_a_batched_base_env_or_a_shared_transform_is_refused():
    serial = SerialEnv(1, functools.partial(DMControlEnv, "cartpole", "balance"))
    with pytest.raises(TypeError, match="inside each worker"):
        TransformedEnv(serial, HiddenModeTransform(TASKS))
    transform = HiddenModeTransform(TASKS)
    TransformedEnv(DMControlEnv("cartpole", "balance"), transform)
    with pytest.raises(ValueError, match="already drives another env"):
        TransformedEnv(DMControlEnv("cartpole", "balance"), transform)
    env = _composed()
    with pytest.raises(ValueError, match="append only one"):
        env.append_transform(HiddenModeTransform(TASKS))


def test_set_seed_reproduces_modes_and_initial_states_whatever_task_was_active():
    def episodes(env):
        tds = [env.reset() for _ in range(12)]
        return [(int(td["mode"]), round(float(td["position"][0]), 6)) for td in tds]

    env = _composed(seed=3)
    first = episodes(env)
    env.fix_mode("cartpole-swingup")  # reseed while the swingup task is the active one
    env.reset()
    env.fix_mode(None)
    env.set_seed(3)
    assert episodes(env) == first == episodes(_composed(seed=3))
    assert episodes(_composed(seed=4)) != first


def _reset_modes(env, resets=12):
    """``[resets, workers]`` modes of successive resets of a batched env."""
    return torch.stack([env.reset()["mode"] for _ in range(resets)])


def test_serial_workers_switch_independently_and_distinctly_seeded():
    env = SerialEnv(2, functools.partial(_composed, switch_at_reset=True))
    env.set_seed(11)
    modes = _reset_modes(env)
    assert not torch.equal(modes[:, 0], modes[:, 1])
    env.set_seed(11)
    assert torch.equal(_reset_modes(env), modes)
    env.fix_mode("cartpole-swingup")
    assert env.rollout(2)["mode"].eq(1).all()
    env.close()


def test_parallel_workers_switch_independently_and_pass_check_env_specs():
    # one short ParallelEnv: spawning workers costs seconds on the CI machine
    env = ParallelEnv(2, functools.partial(_composed, TASKS, step_switch_prob=0.0))
    try:
        env.set_seed(5)
        check_env_specs(env)
        modes = _reset_modes(env)
        assert not torch.equal(modes[:, 0], modes[:, 1])  # distinct seeds per worker
        env.fix_mode("low-g")  # dispatched to every worker's transform
        assert env.rollout(2)["mode"].eq(2).all() and env.get_fixed_mode() == [2, 2]
    finally:
        env.close()


def test_a_pixel_base_env_renders_the_active_task():
    base = DMControlEnv("cartpole", "balance", from_pixels=True, pixels_only=False)
    env = TransformedEnv(base, HiddenModeTransform([BALANCE, "cartpole-swingup"]))
    env.set_seed(0)
    frames = []
    for mode in (BALANCE, "cartpole-swingup"):
        env.fix_mode(mode)
        frames.append(env.reset()["pixels"].float())
    assert (frames[0] - frames[1]).abs().mean() > 1.0  # pole up vs pole down
