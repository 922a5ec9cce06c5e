"""Mode definitions of a hidden-mode MDP over dm_control: task, physics and reward modes.

A hidden-mode MDP (HM-MDP, Choi & Zhang 1999; paper §2) is a finite set of MDPs -- the
*modes* -- that share the state and action spaces and differ in dynamics and/or reward.
Here a mode is one dm_control ``(domain, task)`` plus two optional changes:

- a :class:`PhysicsChange` that rewrites fields of the MuJoCo model (gravity, body masses,
  actuator gears, friction, geometry sizes) -- a *physics mode* (changes ``Y``, the dynamics);
- a named reward function computed from the physics (:data:`REWARD_MODES`) -- a *reward
  mode* (changes ``R``, the reward), e.g. cheetah running backward.

Modes that differ only in ``task`` are *task modes*. Descriptions are parsed with
:func:`parse_mode` from strings (``"cartpole-balance"``, ``"cheetah-run_backward"``) or
dicts (``{"base": "cartpole-balance", "gravity": [0, 0, -4.9]}``).

Physics changes live in :mod:`~torchrl_options.envs.physics`, reward functions in
:mod:`~torchrl_options.envs.reward_modes`; this module imports nothing else of the package.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from dm_control import suite

from torchrl_options.envs.physics import PhysicsChange
from torchrl_options.envs.reward_modes import REWARD_MODES

__all__ = ["Mode", "available_tasks", "parse_mode", "parse_modes"]


def available_tasks() -> dict[str, list[str]]:
    """Returns the dm_control suite tasks as ``{domain: [task, ...]}``."""
    tasks: dict[str, list[str]] = {}
    for domain, task in suite.ALL_TASKS:
        tasks.setdefault(domain, []).append(task)
    return tasks


@dataclass(frozen=True)
class Mode:
    """One mode of the HM-MDP: a dm_control task, optionally changed physics and reward.

    Args:
        domain (str): dm_control domain, e.g. ``"cartpole"``.
        task (str): dm_control task of that domain, e.g. ``"balance"``.
        physics (PhysicsChange, optional): model changes (physics mode).
        reward (str, optional): a key of ``REWARD_MODES[domain]`` (reward mode).
        name (str, optional): display name; defaults to ``"domain-task"`` plus the changes.

    Examples:
        >>> Mode("cartpole", "balance").name
        'cartpole-balance'
        >>> parse_mode("cheetah-run_backward").reward
        'run_backward'
    """

    domain: str
    task: str
    physics: PhysicsChange | None = None
    reward: str | None = None
    name: str = field(default="")

    def __post_init__(self) -> None:
        tasks = available_tasks()
        if self.domain not in tasks:
            raise ValueError(
                f"Unknown dm_control domain {self.domain!r}. Accepted domains: {sorted(tasks)}."
            )
        if self.task not in tasks[self.domain]:
            raise ValueError(
                f"Unknown task {self.task!r} for domain {self.domain!r}. Accepted tasks: "
                f"{tasks[self.domain]}; reward modes: {sorted(REWARD_MODES.get(self.domain, {}))}."
            )
        if self.reward is not None and self.reward not in REWARD_MODES.get(self.domain, {}):
            raise ValueError(
                f"Unknown reward mode {self.reward!r} for domain {self.domain!r}. Accepted: "
                f"{sorted(REWARD_MODES.get(self.domain, {}))}."
            )
        if self.physics is not None and self.physics.is_empty():
            object.__setattr__(self, "physics", None)
        if not self.name:
            name = f"{self.domain}-{self.task}"
            if self.reward is not None:
                name = f"{self.domain}-{self.reward}"
            if self.physics is not None:
                name = f"{name}[{self.physics.short_name()}]"
            object.__setattr__(self, "name", name)

    @property
    def kind(self) -> str:
        """``"task"``, ``"physics"``, ``"reward"`` or ``"physics+reward"``."""
        kinds = [k for k, v in (("physics", self.physics), ("reward", self.reward)) if v]
        return "+".join(kinds) if kinds else "task"

    @property
    def task_key(self) -> tuple[str, str]:
        """The dm_control ``(domain, task)`` this mode runs; modes sharing it share physics."""
        return (self.domain, self.task)

    @property
    def reward_function(self) -> Callable[[Any], float] | None:
        """The reward override, or ``None`` for the task's own reward."""
        if self.reward is None:
            return None
        return REWARD_MODES[self.domain][self.reward].function


_PHYSICS_KEYS = {f.name for f in fields(PhysicsChange)}
_MODE_KEYS = {"domain", "task", "base", "physics", "reward", "name"}


def _split_base(base: str) -> tuple[str, str, str | None]:
    """``"domain-task"`` -> (domain, task, reward); reward names resolve to their base task."""
    if not isinstance(base, str) or "-" not in base:
        raise ValueError(
            f"A mode string must look like 'domain-task' (e.g. 'cartpole-balance'), got {base!r}."
        )
    domain, task = base.split("-", 1)
    if task in REWARD_MODES.get(domain, {}) and task not in available_tasks().get(domain, []):
        return domain, REWARD_MODES[domain][task].base_task, task
    return domain, task, None


def parse_mode(description: str | Mapping[str, Any] | Mode) -> Mode:
    """Builds a :class:`Mode` from a string, a dict or a :class:`Mode`.

    Accepted forms:

    - ``"domain-task"``: a task mode, e.g. ``"walker-walk"``;
    - ``"domain-reward_name"`` with ``reward_name`` in ``REWARD_MODES[domain]``: a reward mode
      on the reward's base task, e.g. ``"walker-walk_backward"``;
    - a dict with ``"base"`` (a string as above) or ``"domain"`` + ``"task"``, optional
      ``"reward"``, ``"name"``, and the physics changes either under ``"physics"`` or as
      top-level keys (``gravity``, ``body_mass_scale``, ``actuator_gear_scale``,
      ``friction_scale``, ``geom_size_scale``).

    Args:
        description: the mode description.

    Returns:
        the parsed :class:`Mode`.

    Examples:
        >>> parse_mode({"base": "cartpole-balance", "gravity": [0, 0, -4.9]}).kind
        'physics'
    """
    if isinstance(description, Mode):
        return description
    if isinstance(description, str):
        domain, task, reward = _split_base(description)
        return Mode(domain, task, reward=reward)
    if not isinstance(description, Mapping):
        raise TypeError(f"A mode must be a str, a dict or a Mode, got {type(description)}.")
    unknown = set(description) - _MODE_KEYS - _PHYSICS_KEYS
    if unknown:
        raise ValueError(
            f"Unknown keys {sorted(unknown)} in mode {dict(description)!r}. Accepted keys: "
            f"{sorted(_MODE_KEYS | _PHYSICS_KEYS)}."
        )
    reward = description.get("reward")
    if "base" in description:
        domain, task, base_reward = _split_base(description["base"])
        reward = reward if reward is not None else base_reward
    elif "domain" in description and "task" in description:
        domain, task = description["domain"], description["task"]
    else:
        raise ValueError(f"Mode {dict(description)!r} needs 'base' or both 'domain' and 'task'.")
    physics_kwargs = dict(description.get("physics") or {})
    physics_kwargs.update({k: v for k, v in description.items() if k in _PHYSICS_KEYS})
    unknown = set(physics_kwargs) - _PHYSICS_KEYS
    if unknown:
        raise ValueError(
            f"Unknown physics keys {sorted(unknown)}; accepted: {sorted(_PHYSICS_KEYS)}."
        )
    physics = PhysicsChange(**physics_kwargs) if physics_kwargs else None
    return Mode(domain, task, physics=physics, reward=reward, name=description.get("name", ""))


def parse_modes(descriptions: Sequence[str | Mapping[str, Any] | Mode]) -> list[Mode]:
    """Parses a non-empty list of modes and checks that their names are unique."""
    if isinstance(descriptions, (str, Mapping, Mode)) or len(descriptions) == 0:
        raise ValueError("modes must be a non-empty list of mode descriptions.")
    modes = [parse_mode(d) for d in descriptions]
    names = [m.name for m in modes]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"Mode names must be unique; repeated: {duplicates}.")
    return modes
