"""Reach the hidden-mode env(s) under ``TransformedEnv`` and ``SerialEnv``/``ParallelEnv``.

``TransformedEnv.state_dict()`` only holds its transforms' state, so the switching state
(current mode, generator, schedule frames) of the wrapped
:class:`~torchrl_options.envs.HiddenModeDMControlEnv` workers is saved and restored with
:func:`mode_state_dict` / :func:`load_mode_state_dict`, which unwrap the transforms and use
the batched env's own per-worker ``state_dict`` (``{"worker0": ..., ...}``).

Examples:
    >>> from torchrl_options.envs import make_hidden_mode_env
    >>> env = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=0)
    >>> _ = env.rollout(3)
    >>> state = mode_state_dict(env)  # e.g. torch.save({"env": state, ...}, path)
    >>> load_mode_state_dict(env, state)
    >>> env_mode_names(env)
    ['cartpole-balance', 'cartpole-swingup']
"""

from __future__ import annotations

from typing import Any

from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv

__all__ = [
    "unwrap_env",
    "env_mode_names",
    "env_fixed_mode",
    "mode_state_dict",
    "load_mode_state_dict",
]


def unwrap_env(env: EnvBase) -> EnvBase:
    """The env under every ``TransformedEnv`` layer (a hidden-mode env or a batched env)."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _started(base: EnvBase) -> EnvBase:
    if isinstance(base, (SerialEnv, ParallelEnv)) and base.is_closed:
        base.start()
    return base


def env_mode_names(env: EnvBase) -> list[str]:
    """Mode names of a (possibly transformed / batched) hidden-mode env."""
    base = _started(unwrap_env(env))
    if isinstance(base, SerialEnv):
        return unwrap_env(base._envs[0]).mode_names
    if isinstance(base, ParallelEnv):
        return base.get_mode_names()[0]
    if not hasattr(type(base), "mode_names"):
        raise TypeError(f"{type(base).__name__} is not a hidden-mode env (no mode_names).")
    return base.mode_names


def env_fixed_mode(env: EnvBase) -> int | None:
    """Fixed mode of the env (of its first worker when batched)."""
    base = _started(unwrap_env(env))
    if isinstance(base, SerialEnv):
        return unwrap_env(base._envs[0]).fixed_mode
    if isinstance(base, ParallelEnv):
        return base.get_fixed_mode()[0]
    return base.fixed_mode


def mode_state_dict(env: EnvBase) -> dict[str, Any]:
    """Switching state of every hidden-mode worker, for a checkpoint."""
    return dict(_started(unwrap_env(env)).state_dict())


def load_mode_state_dict(env: EnvBase, state: dict[str, Any]) -> None:
    """Restores :func:`mode_state_dict` (same modes, schedule and number of workers)."""
    base = _started(unwrap_env(env))
    if not isinstance(base, ParallelEnv):
        base.load_state_dict(state)
        return
    # TorchRL 0.14.1's ParallelEnv.load_state_dict leaves the worker's shared-memory "done"
    # flag set, so the next reset returns before the worker wrote its output (stale data).
    # The generic method-call path of the worker pipe is a plain request/reply: use it,
    # one worker at a time, with that worker's own state.
    if len(state) != base.num_workers:
        raise ValueError(f"state has {len(state)} workers, the env has {base.num_workers}.")
    for index, channel in enumerate(base.parent_channels):
        channel.send(("set_extra_state", ((state[f"worker{index}"]["_extra_state"],), {})))
        channel.recv()
