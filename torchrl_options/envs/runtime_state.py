"""What a running dm_control env holds between two steps, saved and restored bit for bit.

TorchRL's ``EnvBase.state_dict`` holds transform buffers only, and its ``Collector.state_dict``
notes that "runtime environment state is not generally serializable": a resumed run therefore
starts new episodes from new random streams and cannot reproduce the uninterrupted run. For the
envs this package builds (a ``DMControlEnv``, possibly holding a
:class:`~torchrl_options.envs.task_switch.TaskSwitch`, under its standard transforms) the
runtime state is small and known:

- every dm_control ``Environment``: MuJoCo's full integration state (``mj_getState`` with
  ``mjSTATE_INTEGRATION``: ``qpos``, ``qvel``, actuator state, the constraint solver's warm
  start, controls, applied forces, time), the model arrays that tasks randomise at reset
  (targets, goals, terrain), its step counter and whether its next step resets, and the task's
  ``numpy.random.RandomState`` (the initial states of the coming episodes);
- the transforms' ``state_dict`` (the hidden mode, its chain's generator, the schedule).
  Transforms that keep state outside their ``state_dict`` (or create their buffers lazily, as
  ``CatFrames`` does) are not covered.

:func:`env_runtime_state` returns that state in a ``torch.load(weights_only=True)``-safe form,
:func:`load_env_runtime_state` writes it into an env built the same way. The state a
collector carries between steps (the observation, the option, the step count) lives in its
tensordict: :func:`collector_runtime_state` saves both.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from torchrl_options.checkpoint import (
    numpy_rng_state_from_dict,
    numpy_rng_state_to_dict,
    to_weights_only,
)

__all__ = [
    "collector_runtime_state",
    "env_runtime_state",
    "load_collector_runtime_state",
    "load_env_runtime_state",
]

_FULL_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
# mjModel arrays that dm_control tasks write in initialize_episode (targets, goals, terrain:
# reacher and fish geom_pos, finger site_pos/size, swimmer light_pos, manipulator and stacker
# body_pos/quat, point_mass-hard wrap_prm, quadruped hfield_data, target colours), which
# mj_getState does not hold.
_MODEL_FIELDS = (
    "body_pos", "body_quat", "geom_pos", "geom_quat", "geom_size", "geom_rgba", "site_pos",
    "site_quat", "site_size", "site_rgba", "light_pos", "light_dir", "wrap_prm", "hfield_data",
)  # fmt: skip


def _base_and_transform(env: EnvBase) -> tuple[EnvBase, Any]:
    transform = None
    if isinstance(env, TransformedEnv):
        transform = env.transform
        env = env.base_env
    if isinstance(env, BatchedEnvBase):
        raise NotImplementedError(
            f"env_runtime_state: got a {type(env).__name__}; the runtime state of batched envs "
            "lives in their workers (one env per collector worker is supported)."
        )
    return env, transform


def _dm_control_envs(env: EnvBase) -> list[Any]:
    """The dm_control ``Environment`` objects under a TorchRL dm_control env."""
    from dm_control.rl import control

    from torchrl_options.envs.task_switch import TaskSwitch

    inner = getattr(env, "_env", None)
    while inner is not None and not isinstance(inner, (TaskSwitch, control.Environment)):
        inner = getattr(inner, "_env", None)  # dm_control's pixels.Wrapper keeps it in _env
    if isinstance(inner, TaskSwitch):
        return list(inner.envs)
    if isinstance(inner, control.Environment):
        return [inner]
    raise TypeError(
        f"env_runtime_state supports TorchRL DMControlEnv envs (a dm_control Environment or a "
        f"TaskSwitch in env._env); got {type(env).__name__} holding {type(inner).__name__}."
    )


def _physics_state(physics: Any) -> dict[str, torch.Tensor]:
    model, data = physics.model.ptr, physics.data.ptr
    out = np.empty(mujoco.mj_stateSize(model, _FULL_STATE), dtype=np.float64)
    mujoco.mj_getState(model, data, out, _FULL_STATE)
    fields = {name: torch.from_numpy(getattr(model, name).copy()) for name in _MODEL_FIELDS}
    return {"data": torch.from_numpy(out), "model": fields}


def _set_physics_state(physics: Any, state: dict[str, Any]) -> None:
    model, data = physics.model.ptr, physics.data.ptr
    expected = mujoco.mj_stateSize(model, _FULL_STATE)
    saved = state["data"]
    if saved.numel() != expected:
        raise ValueError(
            f"load_env_runtime_state: the saved physics state has {saved.numel()} numbers, this "
            f"model's has {expected}: the env was not built as the saved one."
        )
    for name, value in state["model"].items():  # after the transforms' physics changes
        target = getattr(model, name)
        if tuple(target.shape) != tuple(value.shape):
            raise ValueError(
                f"load_env_runtime_state: the saved model's {name} has shape "
                f"{tuple(value.shape)}, this model's {tuple(target.shape)}: the env was not "
                "built as the saved one."
            )
        target[...] = value.numpy()
    mujoco.mj_setState(model, data, saved.numpy().astype(np.float64), _FULL_STATE)
    # Derived quantities (positions of bodies, sensors) as the last step left them: dm_control's
    # legacy step relies on them being up to date, and they are functions of the state above.
    mujoco.mj_forward(model, data)


def env_runtime_state(env: EnvBase) -> dict[str, Any]:
    """The runtime state of a dm_control env built by this package (see the module doc).

    Args:
        env (EnvBase): a ``DMControlEnv`` (holding a ``TaskSwitch`` or not), possibly under a
            ``TransformedEnv``. Batched envs are refused (their state lives in the workers).

    Returns:
        a dict of tensors, numbers and strings that ``torch.load(weights_only=True)`` accepts.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import step_mdp
        >>> from torchrl_options.envs import make_hidden_mode_env
        >>> env = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=0)
        >>> now = step_mdp(env.rollout(3)[-1])  # what a collector carries to the next step
        >>> state = env_runtime_state(env)
        >>> _ = torch.manual_seed(1)
        >>> ahead = env.rollout(5, auto_reset=False, tensordict=now.clone())
        >>> twin = make_hidden_mode_env(["cartpole-balance", "cartpole-swingup"], seed=7)
        >>> load_env_runtime_state(twin, state)
        >>> _ = torch.manual_seed(1)
        >>> again = twin.rollout(5, auto_reset=False, tensordict=now.clone())
        >>> bool((ahead == again).all())
        True
    """
    base, transform = _base_and_transform(env)
    envs = [
        {
            "physics": _physics_state(dm_env.physics),
            "step_count": int(dm_env._step_count),
            "reset_next_step": bool(dm_env._reset_next_step),
            "random": numpy_rng_state_to_dict(dm_env.task.random.get_state()),
        }
        for dm_env in _dm_control_envs(base)
    ]
    transforms = {} if transform is None else transform.state_dict()  # keeps its _metadata
    return {"dm_control": envs, "transforms": transforms}


def load_env_runtime_state(env: EnvBase, state: dict[str, Any]) -> None:
    """Writes :func:`env_runtime_state`'s ``state`` into ``env`` (built as the saved env was).

    The transforms' state goes first (the hidden mode's switch sets the active task and its
    physics change), then each dm_control environment's physics, counters and generator.

    Raises:
        ValueError: if ``env`` holds another number of dm_control environments or another
            model than the saved one.
    """
    base, transform = _base_and_transform(env)
    dm_envs = _dm_control_envs(base)
    saved = state["dm_control"]
    if len(saved) != len(dm_envs):
        raise ValueError(
            f"load_env_runtime_state: the state holds {len(saved)} dm_control environments, "
            f"the env {len(dm_envs)}: the env was not built as the saved one."
        )
    has_saved = bool(state["transforms"])
    has_here = transform is not None and len(transform.state_dict()) > 0
    if has_saved != has_here:
        raise ValueError(
            "load_env_runtime_state: only one of the saved env and this one has transforms with "
            "state: the env was not built as the saved one."
        )
    if has_saved:
        transform.load_state_dict(state["transforms"])
    for dm_env, env_state in zip(dm_envs, saved):
        _set_physics_state(dm_env.physics, env_state["physics"])
        dm_env._step_count = int(env_state["step_count"])
        dm_env._reset_next_step = bool(env_state["reset_next_step"])
        # in place: TaskSwitch recognises its generators by identity (a new one means reseeding)
        dm_env.task.random.set_state(numpy_rng_state_from_dict(env_state["random"]))


def _single_process_carrier(collector: Any, caller: str) -> Any:
    """The tensordict a single-process ``Collector`` carries; other collectors are refused."""
    carrier = getattr(collector, "_carrier", None)
    if carrier is None or not isinstance(getattr(collector, "env", None), EnvBase):
        raise NotImplementedError(
            f"{caller} supports a single-process torchrl Collector; got "
            f"{type(collector).__name__} (its envs live in worker processes)."
        )
    return carrier


def collector_runtime_state(collector: Any) -> dict[str, Any]:
    """What a single-env TorchRL ``Collector`` carries between two batches, and its env's state.

    ``Collector.state_dict`` holds the policy and the transforms' buffers, not the tensordict
    the collector steps from (the current observation, option, step count, ...) nor the env's
    runtime state; with both saved, the batches after :func:`load_collector_runtime_state` are
    the ones the saved collector would have yielded (with the same global RNG state).

    Args:
        collector: a ``torchrl.collectors.Collector`` over one (non-batched) env.

    Raises:
        NotImplementedError: for multi-process and distributed collectors, whose envs and
            carried tensordicts live in other processes.
    """
    carrier = _single_process_carrier(collector, "collector_runtime_state")
    state = {
        # TorchRL keeps the carried tensordict in a private attribute and has no public API
        # for it (its Collector.load_state_dict starts a fresh trajectory instead).
        "carrier": to_weights_only(carrier),
        "batch_size": torch.Size(carrier.batch_size),
        "env": env_runtime_state(collector.env),
    }
    if getattr(collector, "track_traj_ids", False):
        # the next trajectory ids; what Collector.state_dict stores, without copying the policy
        state["traj_pool"] = collector._traj_pool.state_dict()
    return state


def load_collector_runtime_state(collector: Any, state: dict[str, Any]) -> None:
    """Restores :func:`collector_runtime_state` into a collector built as the saved one was."""
    old = _single_process_carrier(collector, "load_collector_runtime_state")
    load_env_runtime_state(collector.env, state["env"])
    carrier = TensorDict(state["carrier"], batch_size=state["batch_size"])
    # a fresh carrier holds the reset keys; one saved mid-run also the policy's last outputs
    missing = set(old.keys(True, True)) - set(carrier.keys(True, True))
    if missing:
        raise ValueError(
            "load_collector_runtime_state: the saved carried tensordict lacks "
            f"{sorted(map(str, missing))}, which this collector's env resets: the collector "
            "was not built as the saved one."
        )
    if old.device is not None:
        carrier = carrier.to(old.device)
    else:  # a carrier without a device (policy and env on different devices): leaf by leaf
        for key in old.keys(True, True):
            carrier.set(key, carrier.get(key).to(old.get(key).device))
    collector._carrier = carrier
    if "traj_pool" in state and getattr(collector, "track_traj_ids", False):
        collector._traj_pool.load_state_dict(state["traj_pool"])
