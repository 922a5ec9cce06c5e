"""Hidden-mode dm_control environment: one TorchRL env that switches between modes.

Implements the HM-MDP of paper §2 (Choi & Zhang 1999) over dm_control: a set of
:class:`~torchrl_options.envs.Mode` (task, physics or reward modes sharing observation and
action specs), a Markov chain over them (:class:`~torchrl_options.envs.ModeChain`: transition
matrix X and prior), an optional one-pass continual schedule
(:class:`~torchrl_options.envs.ContinualSchedule`), and a fixed mode for evaluation.

It is an env (a :class:`~torchrl.envs.DMControlWrapper` subclass) rather than a transform
because the mode must act *inside* the worker that owns the MuJoCo physics: in a
:class:`~torchrl.envs.ParallelEnv` each worker builds its own instance, switches
independently and is seeded by ``ParallelEnv.set_seed`` (distinct seeds per worker). Doing
the switching in the wrapper also keeps the per-step cost at a few microseconds.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from dm_control import suite
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical
from torchrl.envs import DMControlWrapper

from torchrl_options.envs.mode_chain import ModeChain
from torchrl_options.envs.modes import Mode, parse_modes
from torchrl_options.envs.physics import ModelDefaults
from torchrl_options.envs.schedule import ContinualSchedule
from torchrl_options.modules._specs import check_positive_int

logger = logging.getLogger(__name__)

__all__ = ["HiddenModeDMControlEnv", "MODE_ONE_HOT_KEY"]

#: Key of the one-hot mode written when ``observable_mode=True`` (the oracle baseline).
MODE_ONE_HOT_KEY = "mode_one_hot"


def check_time_limit(time_limit: Any) -> float | None:
    """Returns ``time_limit`` (``None`` or a float > 0, ``inf`` allowed), else raises naming it:
    dm_control ends an episode once its time reaches the limit, so a limit <= 0 would end
    every episode after one step."""
    if time_limit is None:
        return None
    if isinstance(time_limit, bool) or not isinstance(time_limit, int | float | np.number):
        valid = False
    else:
        valid = float(time_limit) > 0  # NaN fails too
    if not valid:
        raise ValueError(
            "time_limit must be None or a float > 0 (seconds of simulated time; inf for no "
            f"limit), got {time_limit!r}."
        )
    return float(time_limit)


def _spec_signature(env: Any) -> tuple[Any, Any]:
    obs = {k: (tuple(v.shape), np.dtype(v.dtype).str) for k, v in env.observation_spec().items()}
    act = env.action_spec()
    action = (tuple(act.shape), np.asarray(act.minimum).tolist(), np.asarray(act.maximum).tolist())
    return obs, action


class HiddenModeDMControlEnv(DMControlWrapper):
    """dm_control env whose task, physics or reward is a hidden mode that switches.

    Mode selection at each reset, by priority: the fixed mode (:meth:`fix_mode`, for
    evaluation), else the continual ``schedule``, else the Markov chain (``prior`` at the
    first reset, then row ``X[m]`` of ``transition_matrix``). With ``step_switch_prob > 0``
    the chain may also switch after a step (physics/reward modes of one task only).

    The mode id is written under ``mode_key`` (``[*B]`` int64) at reset and under
    ``("next", mode_key)`` at each step (the mode that will act at t+1); it is never part of
    the dm_control observation entries, unless ``observable_mode=True`` adds
    ``"mode_one_hot"`` (float64, ``[n_modes]``) that a ``CatTensors`` may append.

    With a schedule, each step counts one frame; when a stage's frames are done the step
    is returned with ``truncated=True`` and the next reset starts the next stage's mode, so
    stage ``i`` gets exactly its frames. A fixed mode pauses frame counting and the chain.

    Args:
        modes (list): mode descriptions (see :func:`~torchrl_options.envs.parse_mode`):
            strings like ``"cartpole-balance"``, dicts, or :class:`Mode`.

    Keyword Args:
        transition_matrix (array-like, optional): X, square, row-stochastic. Default: uniform.
        prior (array-like, optional): first-mode distribution. Default: uniform.
        switch_at_reset (bool): draw a new mode from X at every reset. Defaults to ``True``.
        step_switch_prob (float): per-step probability of a draw from X. Defaults to 0.
        schedule (ContinualSchedule, optional): one-pass (mode, frames) stages; exclusive
            with ``transition_matrix``/``prior``/``step_switch_prob``.
        observable_mode (bool): write the one-hot mode (oracle). Defaults to ``False``.
        mode_key (str or None): key of the mode id. Defaults to ``"mode"``. ``None`` writes
            no mode at all (fully hidden, the cheapest per step; ``current_mode`` still says it).
        time_limit (float, optional): dm_control episode time limit in seconds, > 0 (``inf``:
            none). Defaults to each task's own limit.
        seed (int, optional): seed of the chain and of every dm_control task.
        from_pixels, pixels_only, frame_skip, device: as in :class:`~torchrl.envs.DMControlEnv`
            (``frame_skip`` an int >= 1).

    Examples:
        >>> env = HiddenModeDMControlEnv(
        ...     ["cartpole-balance", {"base": "cartpole-balance", "gravity": [0, 0, -4.9]}],
        ...     transition_matrix=[[0.0, 1.0], [1.0, 0.0]], prior=[1.0, 0.0], seed=0)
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
        switch_at_reset: bool = True,
        step_switch_prob: float = 0.0,
        schedule: ContinualSchedule | None = None,
        observable_mode: bool = False,
        mode_key: str | None = "mode",
        time_limit: float | None = None,
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        check_time_limit(time_limit)
        check_positive_int("frame_skip", kwargs.get("frame_skip", 1))
        super().__init__(
            modes=modes,
            transition_matrix=transition_matrix,
            prior=prior,
            switch_at_reset=switch_at_reset,
            step_switch_prob=step_switch_prob,
            schedule=schedule,
            observable_mode=observable_mode,
            mode_key=mode_key,
            time_limit=time_limit,
            seed=seed,
            **kwargs,
        )

    # ------------------------------------------------------------------ construction
    def _check_kwargs(self, kwargs: dict) -> None:
        if "modes" not in kwargs:
            raise TypeError("HiddenModeDMControlEnv requires `modes`.")

    def _build_env(  # type: ignore[override]
        self,
        modes: Sequence[Any],
        transition_matrix: Any,
        prior: Any,
        switch_at_reset: bool,
        step_switch_prob: float,
        schedule: ContinualSchedule | None,
        observable_mode: bool,
        mode_key: str | None,
        time_limit: float | None,
        seed: int | None,
        from_pixels: bool = False,
        pixels_only: bool = False,
        **kwargs: Any,
    ) -> Any:
        self._modes = parse_modes(modes)
        self._mode_names = [m.name for m in self._modes]
        self._mode_key = mode_key
        self._observable_mode = bool(observable_mode)
        self._initial_seed = seed
        task_keys: list[tuple[str, str]] = []
        for mode in self._modes:
            if mode.task_key not in task_keys:
                task_keys.append(mode.task_key)
        self._mode_env_index = [task_keys.index(m.task_key) for m in self._modes]
        # suite task constructors take the time limit themselves (not environment_kwargs).
        task_kwargs = {} if time_limit is None else {"time_limit": float(time_limit)}
        self._dm_envs = []
        for domain, task in task_keys:
            env = suite.load(domain, task, task_kwargs=task_kwargs)
            env = DMControlWrapper._build_env(
                self, env, from_pixels=from_pixels, pixels_only=pixels_only, **kwargs
            )
            self._dm_envs.append(env)
        self._defaults = [ModelDefaults(env.physics.model) for env in self._dm_envs]
        for mode, env_index in zip(self._modes, self._mode_env_index):
            if mode.physics is not None:
                self._defaults[env_index].check(mode.physics, mode.name)
        self._check_same_specs(task_keys)

        if schedule is not None:
            exclusive = {
                "transition_matrix": transition_matrix is not None,
                "prior": prior is not None,
                "step_switch_prob": step_switch_prob != 0,
            }
            clash = [k for k, v in exclusive.items() if v]
            if clash:
                raise ValueError(f"schedule drives the modes; do not also pass {clash}.")
            if not isinstance(schedule, ContinualSchedule):
                raise TypeError(f"schedule must be a ContinualSchedule, got {type(schedule)}.")
            schedule = schedule.resolve(self._mode_names)
        if step_switch_prob and len(task_keys) > 1:
            raise ValueError(
                "step_switch_prob > 0 switches modes mid-episode, which only physics and reward "
                f"modes of one dm_control task allow; these modes use {len(task_keys)} tasks "
                f"{task_keys}. Switch task modes at resets (switch_at_reset=True)."
            )
        self._chain = ModeChain(
            len(self._modes),
            transition_matrix=transition_matrix,
            prior=prior,
            switch_at_reset=switch_at_reset,
            step_switch_prob=step_switch_prob,
            seed=seed,
        )
        self._schedule = schedule
        self._fixed_mode: int | None = None
        self._active_mode: int | None = None
        self._mode_tensors = [torch.tensor(i, dtype=torch.int64) for i in range(len(self._modes))]
        self._one_hots = torch.eye(len(self._modes), dtype=torch.float64).unbind(0)
        return self._dm_envs[0]

    def _check_same_specs(self, task_keys: list[tuple[str, str]]) -> None:
        reference = _spec_signature(self._dm_envs[0])
        for key, env in zip(task_keys[1:], self._dm_envs[1:]):
            signature = _spec_signature(env)
            for part, index in (("observation", 0), ("action", 1)):
                if signature[index] != reference[index]:
                    raise ValueError(
                        f"All modes must share observation and action specs, but the {part} spec "
                        f"of {'-'.join(key)} ({signature[index]}) differs from that of "
                        f"{'-'.join(task_keys[0])} ({reference[index]})."
                    )

    def _make_specs(self, env: Any) -> None:
        super()._make_specs(env)
        num_modes = len(self._modes)
        if self._mode_key is not None:
            self.observation_spec[self._mode_key] = Categorical(
                num_modes, shape=self.batch_size, dtype=torch.int64, device=self.device
            )
        if self._observable_mode:
            self.observation_spec[MODE_ONE_HOT_KEY] = Bounded(
                0.0,
                1.0,
                shape=(*self.batch_size, num_modes),
                dtype=torch.float64,
                device=self.device,
            )

    def _init_env(self, seed: int | None = None) -> int | None:
        return self.set_seed(self._initial_seed if seed is None else seed)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # One independent stream per dm_control task and one for the mode chain.
        children = np.random.SeedSequence(seed).spawn(len(self._dm_envs) + 1)
        for env, child in zip(self._dm_envs, children):
            env.task._random = np.random.RandomState(child.generate_state(1)[0])
        self._chain.seed(int(children[-1].generate_state(1)[0]))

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
        return self._active_mode

    @property
    def fixed_mode(self) -> int | None:
        """Index of the fixed mode, or ``None`` when the chain/schedule choose."""
        return self._fixed_mode

    @property
    def mode_chain(self) -> ModeChain:
        """The Markov chain over modes (X, prior, generator)."""
        return self._chain

    @property
    def schedule(self) -> ContinualSchedule | None:
        """The continual schedule (modes as indices), if any."""
        return self._schedule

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

    def get_fixed_mode(self) -> int | None:
        """:attr:`fixed_mode` as a method (dispatchable by ``ParallelEnv``)."""
        return self._fixed_mode

    def fix_mode(self, mode: int | str | None) -> None:
        """Fixes the mode from the next reset on (evaluation); ``None`` releases it."""
        self._fixed_mode = None if mode is None else self.mode_index(mode)

    # ------------------------------------------------------------------ switching
    def _activate(self, mode: int) -> None:
        if mode == self._active_mode:
            return
        env_index = self._mode_env_index[mode]
        if self._active_mode is not None:
            previous = self._mode_env_index[self._active_mode]
            if previous != env_index:
                self._defaults[previous].restore(self._dm_envs[previous].physics.model)
                self._dm_envs[previous].task.__dict__.pop("get_reward", None)
        self._env = self._dm_envs[env_index]
        self._defaults[env_index].apply(self._env.physics.model, self._modes[mode].physics)
        # A reward mode replaces the task's get_reward on the instance, so dm_control
        # computes only the mode's reward (inside its own step, frame skip included).
        task = self._env.task
        reward_function = self._modes[mode].reward_function
        if reward_function is None:
            task.__dict__.pop("get_reward", None)
        else:
            task.get_reward = reward_function
        self._active_mode = mode

    def _mode_for_reset(self) -> int:
        if self._fixed_mode is not None:
            return self._fixed_mode
        if self._schedule is not None:
            return int(self._schedule.current_mode)
        return self._chain.on_reset()

    def read_obs(self, observations: Any) -> dict[str, Any]:
        # Writing the mode into the observation dict (before GymLikeEnv builds the
        # TensorDict) costs a dict insertion per step instead of a TensorDict.set.
        out = super().read_obs(observations)
        mode = self._active_mode
        if self._mode_key is not None:
            out[self._mode_key] = self._mode_tensors[mode].clone()
        if self._observable_mode:
            out[MODE_ONE_HOT_KEY] = self._one_hots[mode].clone()
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        # Physics changes are written before dm_control's reset so that
        # initialize_episode (and its after_reset forward pass) sees the mode's model.
        self._activate(self._mode_for_reset())
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        if self._fixed_mode is not None:
            return out
        if self._schedule is not None:
            if self._schedule.advance(1):
                # The task changes: end the episode as a time limit would (bootstrap).
                out.set("truncated", torch.ones_like(out.get("truncated")))
                out.set("done", torch.ones_like(out.get("done")))
        elif self._chain.step_switch_prob > 0:
            mode = self._chain.on_step()
            if mode != self._active_mode:
                self._activate(mode)
                if self._mode_key is not None:
                    out.set(self._mode_key, self._mode_tensors[mode].clone())
                if self._observable_mode:
                    out.set(MODE_ONE_HOT_KEY, self._one_hots[mode].clone())
        return out

    # ------------------------------------------------------------------ checkpointing
    def get_extra_state(self) -> dict[str, Any]:
        """Switching state for ``state_dict``: chain, schedule, fixed and active mode."""
        return {
            "chain": self._chain.state_dict(),
            "schedule": None if self._schedule is None else self._schedule.state_dict(),
            "fixed_mode": self._fixed_mode,
            "active_mode": self._active_mode,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores :meth:`get_extra_state` (called by ``load_state_dict``)."""
        self._chain.load_state_dict(state["chain"])
        if (state["schedule"] is None) != (self._schedule is None):
            raise ValueError("Checkpoint and env disagree on whether a schedule is used.")
        if self._schedule is not None:
            self._schedule.load_state_dict(state["schedule"])
        self._fixed_mode = state["fixed_mode"]
        if state["active_mode"] is not None:
            self._activate(int(state["active_mode"]))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(modes={self._mode_names}, current_mode={self._active_mode}, "
            f"fixed_mode={self._fixed_mode}, batch_size={self.batch_size})"
        )
