"""The dm_control tasks of one domain behind one ``dm_env`` interface, for a hidden-mode transform.

A :class:`~torchrl_options.envs.HiddenModeTransform` appended to a stock
:class:`~torchrl.envs.DMControlEnv` puts a :class:`TaskSwitch` where the base env keeps its
dm_control environment (``base_env._env``, under the pixel wrapper when there is one). The
switch holds that environment plus one per other task of the domain that the modes use, steps
the active one, writes a mode's physics change into its MuJoCo model (undone bit for bit, see
:class:`~torchrl_options.envs.ModelDefaults`) and sets a reward mode's reward on its task.

It also is where TorchRL's seeding lands: ``DMControlEnv.set_seed(s)`` writes a new
``numpy.random.RandomState(s)`` into the active task and resets the env. :meth:`TaskSwitch.reset`
notices the new generator, gives it to the base env's own task (so a single-task env streams as
a bare ``DMControlEnv`` seeded with ``s``), derives independent streams for the other tasks and
for the mode chain, and tells the transform (``on_seed``). Each worker of a ``ParallelEnv`` or
``SerialEnv`` is seeded with its own ``s``, so each switches independently.

Finally, TorchRL envs forward unknown attributes down to their dm_control environment
(``TransformedEnv`` → ``base_env`` → ``_env``; ``SerialEnv``/``ParallelEnv`` dispatch calls to
their workers): the switch forwards the transform's public mode API (:data:`MODE_API`) to it, so
``env.fix_mode("cartpole-swingup")`` works on the outermost env, batched or not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import dm_env
import numpy as np
from dm_control import suite
from dm_control.suite.wrappers import pixels
from torchrl.envs import DMControlWrapper, EnvBase

from torchrl_options.envs.physics import ModelDefaults, PhysicsChange

__all__ = ["MODE_API", "TaskSwitch", "spec_signature"]

#: Attributes of the hidden-mode transform reachable from the env through the switch.
MODE_API = frozenset(
    {
        "current_mode",
        "fix_mode",
        "fixed_mode",
        "get_fixed_mode",
        "get_mode_names",
        "get_mode_state",
        "mode_chain",
        "mode_index",
        "mode_names",
        "mode_transform",
        "modes",
        "num_modes",
        "schedule",
        "set_mode_state",
    }
)


# DMControlEnv constructor kwargs that are not the dm_control task's own kwargs.
_NOT_TASK_KWARGS = frozenset(
    {"env_name", "task_name", "from_pixels", "pixels_only", "camera_id", "render_kwargs"}
    | {"_seed", "random"}
)


def spec_signature(env: Any) -> tuple[Any, Any]:
    """``(observation, action)`` spec summary of a dm_control env: shapes, dtypes and bounds."""
    obs = {k: (tuple(v.shape), np.dtype(v.dtype).str) for k, v in env.observation_spec().items()}
    act = env.action_spec()
    action = (tuple(act.shape), np.asarray(act.minimum).tolist(), np.asarray(act.maximum).tolist())
    return obs, action


def _copy_draw(random: np.random.RandomState) -> list[int]:
    """Four 32-bit words drawn from a copy of ``random`` (the original stream is untouched)."""
    copy = np.random.RandomState()
    copy.set_state(random.get_state())
    return copy.randint(0, 2**32, size=4, dtype=np.uint64).tolist()


class TaskSwitch(dm_env.Environment):
    """dm_control environments of one domain's tasks; the active one steps.

    Built and installed by :class:`~torchrl_options.envs.HiddenModeTransform`; not meant to be
    built by hand. Index 0 is the base env's own environment.

    Args:
        envs (sequence of dm_control ``control.Environment``): same observation and action specs.
        owner: the object that :data:`MODE_API` attributes are forwarded to (the transform).
        on_seed (callable): called with the mode chain's new seed when TorchRL reseeds the env.
        task_keys (sequence of (domain, task), optional): what ``envs`` run, for messages.

    Examples:
        >>> from dm_control import suite
        >>> from torchrl_options.envs import PhysicsChange
        >>> switch = TaskSwitch(
        ...     [suite.load("cartpole", "balance"), suite.load("cartpole", "swingup")],
        ...     owner=None, on_seed=lambda seed: None)
        >>> switch.activate(1, PhysicsChange(gravity=[0, 0, -2.0]), None)
        >>> float(switch.physics.model.opt.gravity[2]), switch.active_index
        (-2.0, 1)
        >>> switch.activate(0, None, None)
        >>> float(switch.envs[1].physics.model.opt.gravity[2])  # the defaults written back
        -9.81
    """

    def __init__(
        self,
        envs: Sequence[Any],
        *,
        owner: Any,
        on_seed: Callable[[int], None],
        task_keys: Sequence[tuple[str, str]] | None = None,
    ) -> None:
        self.envs = list(envs)
        self.task_keys = list(task_keys) if task_keys is not None else []
        self._holder: Any = None
        self.defaults = [ModelDefaults(env.physics.model) for env in self.envs]
        self.owner = owner
        self.on_seed = on_seed
        self.active_index = 0
        self._active = self.envs[0]
        self._randoms = [env.task._random for env in self.envs]
        self.chain_seed = self.reseed(self.envs[0].task._random)

    @classmethod
    def for_env(
        cls,
        base: EnvBase,
        task_keys: Sequence[tuple[str, str]],
        *,
        owner: Any,
        on_seed: Callable[[int], None],
    ) -> TaskSwitch:
        """The switch for ``base`` (a ``DMControlEnv``) and the tasks ``task_keys`` of its domain:
        its own environment first, the other tasks built with its task kwargs (time limit, ...).
        Checks the base env and that every task has its observation and action specs; call
        :meth:`install` to put it in the env."""
        if not isinstance(base, DMControlWrapper):
            raise TypeError(
                "HiddenModeTransform must be appended to a torchrl.envs.DMControlEnv (inside "
                "each worker for a batched env: ParallelEnv(n, lambda: TransformedEnv("
                f"DMControlEnv(...), HiddenModeTransform(...)))), got {type(base).__name__}."
            )
        holder = base._env if isinstance(base._env, pixels.Wrapper) else base
        if isinstance(holder._env, TaskSwitch):
            raise ValueError("This env already has a HiddenModeTransform; append only one.")
        domain = task_keys[0][0]
        base_key = (getattr(base, "env_name", None), getattr(base, "task_name", None))
        if base_key[0] != domain:
            raise ValueError(
                f"The modes are of dm_control domain {domain!r} but the base env runs "
                f"{'-'.join(map(str, base_key))!r}: append the transform to a DMControlEnv of "
                f"domain {domain!r}."
            )
        task_kwargs = {
            k: v for k, v in base._constructor_kwargs.items() if k not in _NOT_TASK_KWARGS
        }
        keys = [base_key] + [key for key in task_keys if key != base_key]
        envs = [holder._env] + [
            suite.load(domain, task, task_kwargs=dict(task_kwargs)) for domain, task in keys[1:]
        ]
        reference = spec_signature(envs[0])
        for key, env in zip(keys[1:], envs[1:]):
            signature = spec_signature(env)
            for part, index in (("observation", 0), ("action", 1)):
                if signature[index] != reference[index]:
                    raise ValueError(
                        f"All modes must share observation and action specs, but the {part} "
                        f"spec of {'-'.join(key)} ({signature[index]}) differs from that of the "
                        f"base env's {'-'.join(keys[0])} ({reference[index]})."
                    )
        switch = cls(envs, owner=owner, on_seed=on_seed, task_keys=keys)
        switch._holder = holder
        return switch

    def install(self) -> None:
        """Puts the switch where the base env (or its pixel wrapper) keeps its environment."""
        self._holder._env = self

    # ------------------------------------------------------------------ switching
    def activate(
        self,
        index: int,
        physics: PhysicsChange | None,
        reward_function: Callable[[Any], float] | None,
    ) -> None:
        """Makes ``envs[index]`` active with ``physics`` and ``reward_function`` (``None``: the
        defaults); the previously active environment gets its defaults back."""
        if index != self.active_index:
            previous = self._active
            self.defaults[self.active_index].restore(previous.physics.model)
            previous.task.__dict__.pop("get_reward", None)
            self.active_index = index
            self._active = self.envs[index]
        self.defaults[index].apply(self._active.physics.model, physics)
        # The reward mode replaces the task's get_reward on the instance, so dm_control computes
        # only the mode's reward, inside its own step (frame skip included).
        task = self._active.task
        if reward_function is None:
            task.__dict__.pop("get_reward", None)
        else:
            task.get_reward = reward_function

    def reseed(self, random: np.random.RandomState) -> int:
        """Gives ``random`` to task 0, independent streams derived from it to the other tasks;
        returns the seed of the mode chain's stream (a function of ``random``'s state only)."""
        children = np.random.SeedSequence(_copy_draw(random)).spawn(len(self.envs))
        self._randoms = [random] + [
            np.random.RandomState(int(child.generate_state(1)[0])) for child in children[1:]
        ]
        for env, stream in zip(self.envs, self._randoms):
            env.task._random = stream
        return int(children[0].generate_state(1)[0])

    # ------------------------------------------------------------------ dm_env.Environment
    def reset(self) -> dm_env.TimeStep:
        active = self._active
        random = active.task._random
        if random is not self._randoms[self.active_index]:
            # TorchRL's DMControlEnv.set_seed installed a new generator, then reset the env.
            self.chain_seed = self.reseed(random)
            self.on_seed(self.chain_seed)
            active = self._active  # on_seed may have switched back to task 0
        return active.reset()

    def step(self, action: Any) -> dm_env.TimeStep:
        return self._active.step(action)

    def observation_spec(self) -> Any:
        return self._active.observation_spec()

    def action_spec(self) -> Any:
        return self._active.action_spec()

    def reward_spec(self) -> Any:
        return self._active.reward_spec()

    def discount_spec(self) -> Any:
        return self._active.discount_spec()

    def close(self) -> None:
        for env in self.envs:
            env.close()

    @property
    def physics(self) -> Any:
        """Physics of the active task (rendering, state)."""
        return self._active.physics

    @property
    def task(self) -> Any:
        """The active dm_control task."""
        return self._active.task

    @property
    def active_env(self) -> Any:
        """The active dm_control environment."""
        return self._active

    def __getattr__(self, name: str) -> Any:
        # only reached when normal lookup fails; guard against recursion before __init__ ran
        if name.startswith("__") or "_active" not in self.__dict__:
            raise AttributeError(name)
        if name in MODE_API:
            return getattr(self.__dict__["owner"], name)
        return getattr(self.__dict__["_active"], name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(tasks={len(self.envs)}, active_index={self.active_index})"
