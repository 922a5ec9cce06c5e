"""Hidden modes as a TorchRL transform: append them to any stock ``DMControlEnv`` of their domain.

Implements the HM-MDP of paper §2 (Choi & Zhang 1999) over dm_control: a set of
:class:`~torchrl_options.envs.Mode` (task, physics or reward modes of one domain, sharing
observation and action specs), a Markov chain over them (:class:`~torchrl_options.envs.ModeChain`:
transition matrix X and prior), an optional one-pass continual schedule
(:class:`~torchrl_options.envs.ContinualSchedule`), and a fixed mode for evaluation.

The transform acts inside the env that owns the MuJoCo physics: in a ``ParallelEnv`` it belongs
in each worker's ``create_env_fn`` (``ParallelEnv(n, lambda: TransformedEnv(DMControlEnv(...),
HiddenModeTransform(...)))``), where each worker switches on its own, seeded by
``ParallelEnv.set_seed`` (see :class:`~torchrl_options.envs.TaskSwitch` for how the seed
reaches the chain).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import EnvBase, Transform, TransformedEnv

from torchrl_options.envs.mode_chain import ModeChain
from torchrl_options.envs.modes import Mode, parse_modes
from torchrl_options.envs.schedule import ContinualSchedule
from torchrl_options.envs.task_switch import TaskSwitch

logger = logging.getLogger(__name__)

__all__ = ["HiddenModeTransform", "MODE_ONE_HOT_KEY"]

#: Key of the one-hot mode written when ``observable_mode=True`` (the oracle baseline).
MODE_ONE_HOT_KEY = "mode_one_hot"


@dataclass
class _State:
    """Mutable switching state, shared by the transform and its clones (TorchRL clones the
    transforms before this one to build a ``parent`` env: a clone must act on the same env)."""

    fixed_mode: int | None = None
    active_mode: int | None = None
    switch: TaskSwitch | None = None
    base_env: EnvBase | None = None
    env_index: list[int] = field(default_factory=list)  # mode -> index in switch.envs


class HiddenModeTransform(Transform):
    """Switches the task, physics or reward of a ``DMControlEnv`` between hidden modes.

    Mode selection at each reset, by priority: the fixed mode (:meth:`fix_mode`, for
    evaluation), else the continual ``schedule``, else the Markov chain (``prior`` at the first
    reset, then row ``X[m]`` of ``transition_matrix``). With ``step_switch_prob > 0`` the chain
    may also switch after a step (physics/reward modes of one task only).

    A physics mode is written into the MuJoCo model before dm_control's reset (its initial
    state sees the mode's model) and undone exactly when left; a reward mode replaces the
    task's reward by one computed from the physics; a task mode makes another dm_control task
    of the same domain (built here, with the base env's task kwargs, e.g. its time limit) the
    one the base env steps.

    The mode id is written under ``mode_key`` (``[*B]`` int64) at reset and under
    ``("next", mode_key)`` at each step (the mode that acts at t+1); it is never part of the
    dm_control observation entries, unless ``observable_mode=True`` adds ``"mode_one_hot"``
    (float64, ``[n_modes]``) that a ``CatTensors`` may append to the observation.

    With a schedule, each step counts one frame; when a stage's frames are done the step is
    returned with ``truncated=True`` and the next reset starts the next stage's mode, so stage
    ``i`` gets exactly its frames. A fixed mode pauses frame counting and the chain.

    Seeding: ``env.set_seed(s)`` seeds the base env's task as usual; the other tasks and the
    chain get streams derived from it, and the chain restarts (next reset draws from the prior).
    ``state_dict()`` / ``load_state_dict()`` hold the switching state (chain generator and
    mode, schedule frames, fixed and active mode). The mode API (:meth:`fix_mode`,
    :attr:`mode_names`, ...) is also reachable on the env itself, batched or not:
    ``env.fix_mode(m)``.

    Args:
        modes (list): mode descriptions (see :func:`~torchrl_options.envs.parse_mode`):
            strings like ``"cartpole-balance"``, dicts, or :class:`~torchrl_options.envs.Mode`,
            all of the base env's dm_control domain.

    Keyword Args:
        transition_matrix (array-like, optional): X, square, row-stochastic. Default: uniform.
        prior (array-like, optional): first-mode distribution. Default: uniform.
        schedule (ContinualSchedule or list of (mode, frames), optional): one-pass stages;
            exclusive with ``transition_matrix``/``prior``/``step_switch_prob``.
        switch_at_reset (bool): draw a new mode from X at every reset. Defaults to ``True``.
        step_switch_prob (float): per-step probability of a draw from X. Defaults to 0.
        observable_mode (bool): write the one-hot mode (oracle). Defaults to ``False``.
        mode_key (str or None): key of the mode id. Defaults to ``"mode"``. ``None`` writes no
            mode at all (fully hidden; :attr:`current_mode` still says it).

    Examples:
        >>> from torchrl.envs import DMControlEnv, TransformedEnv
        >>> env = TransformedEnv(
        ...     DMControlEnv("cartpole", "balance", frame_skip=2),
        ...     HiddenModeTransform(
        ...         ["cartpole-balance", {"base": "cartpole-balance", "gravity": [0, 0, -4.9]}],
        ...         transition_matrix=[[0.0, 1.0], [1.0, 0.0]], prior=[1.0, 0.0]))
        >>> _ = env.set_seed(0)
        >>> [int(env.reset()["mode"]) for _ in range(3)]
        [0, 1, 0]
        >>> env.fix_mode("cartpole-balance")
        >>> int(env.rollout(3)["next", "mode"][-1])
        0
    """

    def __init__(
        self,
        modes: Sequence[str | Mapping[str, Any] | Mode],
        *,
        transition_matrix: Any = None,
        prior: Any = None,
        schedule: ContinualSchedule | Sequence[tuple[str | int, int]] | None = None,
        switch_at_reset: bool = True,
        step_switch_prob: float = 0.0,
        observable_mode: bool = False,
        mode_key: str | None = "mode",
    ) -> None:
        super().__init__()
        self._modes = parse_modes(modes)
        self._mode_names = [m.name for m in self._modes]
        domains = sorted({m.domain for m in self._modes})
        if len(domains) > 1:
            raise ValueError(
                f"All modes must be of one dm_control domain (the base env's), got {domains}."
            )
        self._domain = domains[0]
        self._task_keys: list[tuple[str, str]] = list(
            dict.fromkeys(m.task_key for m in self._modes)
        )
        if schedule is not None:
            clash = [
                name
                for name, given in (
                    ("transition_matrix", transition_matrix is not None),
                    ("prior", prior is not None),
                    ("step_switch_prob", step_switch_prob != 0),
                )
                if given
            ]
            if clash:
                raise ValueError(f"schedule drives the modes; do not also pass {clash}.")
            if not isinstance(schedule, ContinualSchedule):
                schedule = ContinualSchedule(schedule)
            schedule = schedule.resolve(self._mode_names)
        if step_switch_prob and len(self._task_keys) > 1:
            raise ValueError(
                "step_switch_prob > 0 switches modes mid-episode, which only physics and reward "
                f"modes of one dm_control task allow; these modes use {len(self._task_keys)} "
                f"tasks {self._task_keys}. Switch task modes at resets (switch_at_reset=True)."
            )
        self._chain = ModeChain(
            len(self._modes),
            transition_matrix=transition_matrix,
            prior=prior,
            switch_at_reset=switch_at_reset,
            step_switch_prob=step_switch_prob,
        )
        self._schedule = schedule
        self._mode_key = mode_key
        self._observable_mode = bool(observable_mode)
        self._state = _State()
        self._values: dict[torch.device, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}

    # ------------------------------------------------------------------ attaching to an env
    def set_container(self, container: Transform | EnvBase) -> None:
        super().set_container(container)
        try:
            env = self.container  # the env holding this transform, through Compose layers
        except ValueError:  # torchrl 0.14.1 raises while no env holds the Compose yet
            return
        if env is not None:
            self._attach(env)

    def _attach(self, env: EnvBase) -> None:
        base = env
        while isinstance(base, TransformedEnv):
            base = base.base_env
        state = self._state
        if state.switch is not None:
            if state.base_env is base:
                return  # re-attached (Compose rebuilt, parent env views, auto-unwrapping)
            raise ValueError(
                "This HiddenModeTransform (or a clone) already drives another env; build one "
                "transform per env (e.g. inside each ParallelEnv worker's create_env_fn)."
            )
        switch = TaskSwitch.for_env(base, self._task_keys, owner=self, on_seed=self._on_seed)
        env_index = [switch.task_keys.index(mode.task_key) for mode in self._modes]
        for mode, index in zip(self._modes, env_index):
            if mode.physics is not None:
                switch.defaults[index].check(mode.physics, mode.name)
        switch.install()
        self._chain.seed(switch.chain_seed)
        state.switch, state.base_env, state.env_index = switch, base, env_index
        state.active_mode = None
        logger.debug("HiddenModeTransform attached to %s: tasks %s", base, switch.task_keys)

    def _on_seed(self, chain_seed: int) -> None:
        # TorchRL reseeded the base env: back to the base task's defaults, chain restarted.
        self._state.switch.activate(0, None, None)
        self._state.active_mode = None
        self._chain.seed(chain_seed)

    # ------------------------------------------------------------------ public API
    @property
    def modes(self) -> list[Mode]:
        """The parsed modes, in index order."""
        return list(self._modes)

    @property
    def mode_names(self) -> list[str]:
        """Mode names, in index order."""
        return list(self._mode_names)

    def get_mode_names(self) -> list[str]:
        """Mode names (a method, so that ``ParallelEnv`` can dispatch it to workers)."""
        return self.mode_names

    @property
    def num_modes(self) -> int:
        """Number of modes."""
        return len(self._modes)

    @property
    def current_mode(self) -> int | None:
        """Index of the mode acting now (``None`` before the first reset)."""
        return self._state.active_mode

    @property
    def fixed_mode(self) -> int | None:
        """Index of the fixed mode, or ``None`` when the chain/schedule choose."""
        return self._state.fixed_mode

    def get_fixed_mode(self) -> int | None:
        """:attr:`fixed_mode` as a method (dispatchable by ``ParallelEnv``)."""
        return self._state.fixed_mode

    @property
    def mode_chain(self) -> ModeChain:
        """The Markov chain over modes (X, prior, generator)."""
        return self._chain

    @property
    def schedule(self) -> ContinualSchedule | None:
        """The continual schedule (modes as indices), if any."""
        return self._schedule

    @property
    def mode_key(self) -> str | None:
        """Key of the mode id (``None``: not written)."""
        return self._mode_key

    @property
    def observable_mode(self) -> bool:
        """Whether the one-hot mode is written (the oracle setting)."""
        return self._observable_mode

    @property
    def mode_transform(self) -> HiddenModeTransform:
        """This transform (reachable from the env: ``env.mode_transform``)."""
        return self

    def mode_index(self, mode: int | str) -> int:
        """Index of a mode given by name or index; raises with the accepted names."""
        if isinstance(mode, str):
            if mode not in self._mode_names:
                raise ValueError(f"Unknown mode {mode!r}. Accepted: {self._mode_names}.")
            return self._mode_names.index(mode)
        if isinstance(mode, bool) or not isinstance(mode, (int, np.integer)):
            raise TypeError(f"mode must be a name or an index, got {mode!r}.")
        if not 0 <= int(mode) < len(self._modes):
            raise ValueError(f"Mode index {mode} out of range for modes {self._mode_names}.")
        return int(mode)

    def fix_mode(self, mode: int | str | None) -> None:
        """Fixes the mode from the next reset on (evaluation); ``None`` releases it."""
        self._state.fixed_mode = None if mode is None else self.mode_index(mode)

    # ------------------------------------------------------------------ switching
    def _activate(self, mode: int) -> None:
        state = self._state
        if mode == state.active_mode:
            return
        spec = self._modes[mode]
        state.switch.activate(state.env_index[mode], spec.physics, spec.reward_function)
        state.active_mode = mode

    def _mode_for_reset(self) -> int:
        if self._state.fixed_mode is not None:
            return self._state.fixed_mode
        if self._schedule is not None:
            return int(self._schedule.current_mode)
        return self._chain.on_reset()

    def _write_mode(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = self._values.get(tensordict.device)
        if values is None:
            eye = torch.eye(len(self._modes), dtype=torch.float64, device=tensordict.device)
            ids = torch.arange(len(self._modes), device=tensordict.device)
            values = self._values[tensordict.device] = (list(ids.unbind(0)), list(eye.unbind(0)))
        mode = self._state.active_mode
        if self._mode_key is not None:
            tensordict.set(self._mode_key, values[0][mode].clone())
        if self._observable_mode:
            tensordict.set(MODE_ONE_HOT_KEY, values[1][mode].clone())
        return tensordict

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        if self._state.switch is None:
            raise RuntimeError("HiddenModeTransform is not attached to a DMControlEnv.")
        # before dm_control's reset, so that initialize_episode sees the mode's model and task
        self._activate(self._mode_for_reset())
        return tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._write_mode(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._state.fixed_mode is None:
            if self._schedule is not None:
                if self._schedule.advance(1):
                    # The task changes: end the episode as a time limit would (bootstrap).
                    next_tensordict.set("truncated", torch.ones_like(next_tensordict["truncated"]))
                    next_tensordict.set("done", torch.ones_like(next_tensordict["done"]))
            elif self._chain.step_switch_prob > 0:
                self._activate(self._chain.on_step())
        return self._write_mode(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape, device = observation_spec.shape, observation_spec.device
        if self._mode_key is not None:
            observation_spec[self._mode_key] = Categorical(
                len(self._modes), shape=shape, dtype=torch.int64, device=device
            )
        if self._observable_mode:
            observation_spec[MODE_ONE_HOT_KEY] = Bounded(
                0.0, 1.0, shape=(*shape, len(self._modes)), dtype=torch.float64, device=device
            )
        return observation_spec

    # ------------------------------------------------------------------ checkpointing
    def get_extra_state(self) -> dict[str, Any]:
        """Switching state for ``state_dict``: chain, schedule, fixed and active mode."""
        return {
            "chain": self._chain.state_dict(),
            "schedule": None if self._schedule is None else self._schedule.state_dict(),
            "fixed_mode": self._state.fixed_mode,
            "active_mode": self._state.active_mode,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state` (called by ``load_state_dict``)."""
        if (state["schedule"] is None) != (self._schedule is None):
            raise ValueError("Checkpoint and env disagree on whether a schedule is used.")
        self._chain.load_state_dict(state["chain"])
        if self._schedule is not None:
            self._schedule.load_state_dict(state["schedule"])
        self._state.fixed_mode = state["fixed_mode"]
        if state["active_mode"] is not None and self._state.switch is not None:
            self._activate(int(state["active_mode"]))

    def get_mode_state(self) -> dict[str, Any]:
        """``state_dict()`` under a name that ``ParallelEnv`` dispatches to its workers."""
        return dict(self.state_dict())

    def set_mode_state(self, state: Mapping[str, Any]) -> None:
        """``load_state_dict(state)`` under a name that ``ParallelEnv`` dispatches to workers."""
        self.load_state_dict(dict(state))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(modes={self._mode_names}, current_mode="
            f"{self._state.active_mode}, fixed_mode={self._state.fixed_mode})"
        )
