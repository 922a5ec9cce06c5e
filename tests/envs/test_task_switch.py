"""Tests of TaskSwitch: the dm_env-level switch a HiddenModeTransform installs in DMControlEnv."""

import numpy as np
from dm_control import suite

from torchrl_options.envs import PhysicsChange, TaskSwitch
from torchrl_options.envs.reward_modes import REWARD_MODES


class _Owner:
    fixed_mode = 3


def _switch(seeds):
    envs = [suite.load("cartpole", task) for task in ("balance", "swingup")]
    for env, seed in zip(envs, [0, 1]):
        env.task._random = np.random.RandomState(seed)
    return TaskSwitch(envs, owner=_Owner(), on_seed=seeds.append)


def test_leaving_an_env_restores_its_physics_and_its_own_reward():
    switch = _switch([])
    left = REWARD_MODES["cartpole"]["balance_left"].function
    switch.activate(0, PhysicsChange(gravity=[0, 0, -1.0]), left)
    assert switch.task.get_reward is left
    switch.activate(1, None, None)
    balance = switch.envs[0]
    assert balance.physics.model.opt.gravity[2] == -9.81
    assert "get_reward" not in balance.task.__dict__  # the class's own reward again
    assert switch.active_env is switch.envs[1] and switch.physics is switch.envs[1].physics


def test_a_new_generator_in_the_active_task_reseeds_every_task_and_the_chain():
    seeds: list[int] = []
    switch = _switch(seeds)
    switch.activate(1, None, None)
    # what DMControlEnv.set_seed(7) does: a new RandomState in the active task, then a reset
    fresh = np.random.RandomState(7)
    switch.envs[1].task._random = fresh
    switch.reset()
    assert seeds == [switch.chain_seed]
    assert switch.envs[0].task._random is fresh  # the base env's task streams as TorchRL seeded it
    assert fresh.randint(1 << 30) == np.random.RandomState(7).randint(1 << 30)  # not drawn from
    # the derived streams are a function of the generator's state only
    assert _switch([]).reseed(np.random.RandomState(7)) == seeds[0]
    assert _switch([]).reseed(np.random.RandomState(8)) != seeds[0]
    switch.reset()
    assert len(seeds) == 1  # the same generator again: no reseeding


def test_mode_api_goes_to_the_owner_and_other_attributes_to_the_active_env():
    switch = _switch([])
    assert switch.fixed_mode == 3
    assert switch.control_timestep() == switch.envs[0].control_timestep()
