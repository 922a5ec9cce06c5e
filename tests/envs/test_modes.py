"""Tests of mode definitions and their parsing from strings and dicts."""

import pytest

from torchrl_options.envs import REWARD_MODES, Mode, PhysicsChange, parse_mode
from torchrl_options.envs.modes import parse_modes


def test_string_parses_to_task_mode():
    mode = parse_mode("cartpole-balance_sparse")
    assert (mode.domain, mode.task, mode.kind, mode.name) == (
        "cartpole",
        "balance_sparse",
        "task",
        "cartpole-balance_sparse",
    )


def test_reward_mode_string_resolves_to_its_base_task():
    mode = parse_mode("walker-walk_backward")
    assert (mode.task, mode.reward, mode.kind) == ("walk", "walk_backward", "reward")
    assert mode.reward_function is REWARD_MODES["walker"]["walk_backward"].function


def test_dict_parses_physics_changes_flat_or_nested():
    flat = parse_mode({"base": "cartpole-balance", "gravity": [0, 0, -4.9], "name": "low-g"})
    nested = parse_mode(
        {"domain": "cartpole", "task": "balance", "physics": {"gravity": (0, 0, -4.9)}}
    )
    assert flat.physics == nested.physics == PhysicsChange(gravity=(0.0, 0.0, -4.9))
    assert flat.name == "low-g" and flat.kind == "physics"
    assert nested.name == "cartpole-balance[gravity=(0.0, 0.0, -4.9)]"


def test_unknown_domain_raises_with_the_accepted_domains():
    with pytest.raises(ValueError, match=r"Unknown dm_control domain 'cartpol'.*'cartpole'"):
        parse_mode("cartpol-balance")


def test_unknown_task_raises_with_the_accepted_tasks():
    with pytest.raises(ValueError, match=r"Unknown task 'jump'.*'balance'.*'swingup'"):
        parse_mode("cartpole-jump")


def test_unknown_keys_and_bad_strings_raise():
    with pytest.raises(ValueError, match="Unknown keys"):
        parse_mode({"base": "cartpole-balance", "gravty": [0, 0, -1]})
    with pytest.raises(ValueError, match="domain-task"):
        parse_mode("cartpole")
    with pytest.raises(ValueError, match="Unknown reward mode"):
        Mode("cartpole", "balance", reward="fly")
    with pytest.raises(ValueError, match="unique"):
        parse_modes(["cartpole-balance", "cartpole-balance"])
    with pytest.raises(ValueError, match="non-empty"):
        parse_modes([])
