"""The runtime state of a running env and collector: saved, loaded with weights_only=True, and
continued bit for bit in a twin built with another seed."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv
from torchrl.envs.utils import step_mdp

from torchrl_options.checkpoint import load_checkpoint, save_checkpoint
from torchrl_options.envs import (
    ContinualSchedule,
    collector_runtime_state,
    env_runtime_state,
    load_collector_runtime_state,
    load_env_runtime_state,
    make_hidden_mode_env,
)

# a physics mode (motor reversed) and a reward mode: both change what the next steps give
MODES = [
    "cartpole-balance",
    {"base": "cartpole-balance", "actuator_gear_scale": -1.0, "name": "reversed"},
    "cartpole-park_right",
]


def _env(seed: int, schedule: bool = False):
    stages = ContinualSchedule([(0, 20), (1, 20), (2, 40)]) if schedule else None
    return make_hidden_mode_env(MODES, seed=seed, max_episode_steps=15, schedule=stages)


def _continue(env, carrier, steps=60, seed=1):
    torch.manual_seed(seed)  # the random actions
    return env.rollout(steps, auto_reset=False, tensordict=carrier.clone(),
                       break_when_any_done=False)  # fmt: skip


def _round_trip(state, tmp_path):
    save_checkpoint(tmp_path / "state.pt", {"state": state})
    return load_checkpoint(tmp_path / "state.pt")["state"]  # weights_only=True


@pytest.mark.parametrize("schedule", [False, True])
def test_a_twin_loaded_with_the_state_continues_bit_for_bit(tmp_path, schedule):
    env = _env(0, schedule)
    torch.manual_seed(0)
    lived = env.rollout(27, break_when_any_done=False)  # one episode end, mid-episode now
    carrier = step_mdp(lived[-1])
    state = _round_trip(env_runtime_state(env), tmp_path)
    ahead = _continue(env, carrier)  # crosses episode ends (and, scheduled, a mode switch)
    if schedule:
        assert ahead["mode"].unique().numel() == 2

    twin = _env(7, schedule)
    twin.rollout(4)  # somewhere else entirely
    load_env_runtime_state(twin, state)
    again = _continue(twin, carrier)
    assert (again == ahead).all()

    stranger = _env(7, schedule)  # the same without the state: the check can fail
    stranger.rollout(4)
    assert not (_continue(stranger, carrier) == ahead).all()


@pytest.mark.parametrize("task", ["reacher-easy", "point_mass-hard"])
def test_targets_that_a_task_draws_at_reset_are_restored(tmp_path, task):
    # reacher places its target (geom_pos), point_mass-hard its gains (wrap_prm) in mjModel
    env = make_hidden_mode_env([task], seed=0, max_episode_steps=20)
    torch.manual_seed(0)
    carrier = step_mdp(env.rollout(5)[-1])
    state = _round_trip(env_runtime_state(env), tmp_path)
    ahead = _continue(env, carrier, steps=30)  # and one reset: the next target from the stream
    twin = make_hidden_mode_env([task], seed=9, max_episode_steps=20)
    twin.rollout(3)
    load_env_runtime_state(twin, state)
    assert (_continue(twin, carrier, steps=30) == ahead).all()


def test_a_collector_restored_from_its_state_yields_the_same_batches(tmp_path):
    def make(seed):
        return Collector(_env(seed, schedule=True), None, frames_per_batch=10, total_frames=50)

    collector = make(0)
    torch.manual_seed(0)
    iterator = iter(collector)
    next(iterator), next(iterator)  # past an episode end (15 steps): a second trajectory id
    state = _round_trip(collector_runtime_state(collector), tmp_path)
    rng = torch.get_rng_state()
    expected = [next(iterator) for _ in range(3)]
    collector.shutdown()

    twin = make(3)
    load_collector_runtime_state(twin, state)
    torch.set_rng_state(rng)
    twin_iterator = iter(twin)
    got = [next(twin_iterator) for _ in range(3)]
    twin.shutdown()
    for a, b in zip(got, expected):
        assert (a == b).all()  # trajectory ids included


def test_batched_envs_and_other_collectors_are_refused_by_name():
    batched = SerialEnv(2, lambda: _env(0))
    with pytest.raises(NotImplementedError, match="SerialEnv"):
        env_runtime_state(batched)
    with pytest.raises(NotImplementedError, match="single-process torchrl Collector"):
        collector_runtime_state(object())


def test_an_env_of_another_build_is_refused():
    state = env_runtime_state(_env(0))
    two_tasks = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=0)
    with pytest.raises(ValueError, match="holds 1 dm_control environments, the env 2"):
        load_env_runtime_state(two_tasks, state)  # two dm_control tasks: two environments
    other = make_hidden_mode_env(["walker-walk"], seed=0)
    with pytest.raises(ValueError, match="saved physics state has"):  # another model
        load_env_runtime_state(
            other, {**state, "transforms": env_runtime_state(other)["transforms"]}
        )
    with pytest.raises(ValueError, match="only one of the saved env and this one has transforms"):
        load_env_runtime_state(other, {**state, "transforms": {}})
