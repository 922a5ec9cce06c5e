"""The recipe's config: every key of ``recipes/config/*.yaml``, its type and accepted values, and
the checks of a whole config before training (:func:`validate_config`).

One hydra structured config (a dataclass) per group — ``env``, ``model``, ``loss``, ``optim``,
``exploration``, ``mer``, ``continual``, ``compile``, ``collector``, ``eval``, ``logger``,
``checkpoint`` — under :class:`RecipeConfig`, which adds the top-level keys. The yaml files keep
the defaults and say what each key means; the schema holds no default (every key is ``???``),
only what a value may be: its type annotation, and its range or choices (``check=``). A key that
feeds one argument of a TorchRL / ``torchrl_options`` API has that argument's name
(``model.k``, ``mer.num_inner_batches``, ...).

:func:`validate_config` first calls :func:`check_schema`, which merges a composed config into
:class:`RecipeConfig` (types, unknown and missing keys) and checks every key's range; then it
checks what relates keys and what reads the world (the device, the dm_control tasks, the
reference runs' files). Every failure is a :class:`ConfigError` naming the key and its accepted
values, which the recipe prints as one ``error:`` line with exit code 2. What the config means
beyond single keys (``continual.replay=auto``, the memory's capacity) is here too, next to the
checks that use it: :func:`replay_kind`, :func:`memory_capacity`.

The schema is not in the yaml's ``defaults`` (hydra's own structured-config validation): hydra
would refuse a wrong type while composing, before ``main`` runs, on several lines with exit
code 1, while ``compose`` + ``validate_config`` must refuse every bad config in one message.

Examples:
    >>> from omegaconf import OmegaConf
    >>> try:
    ...     check_schema(OmegaConf.create({"seed": "abc"}))
    ... except ConfigError as err:
    ...     print(err)
    seed must be an integer in [0, 2147483647], got 'abc'
    >>> unknown_key_message("env.frames_per_tasks")  # doctest: +ELLIPSIS
    'unknown key env.frames_per_tasks (did you mean env.frames_per_task?); env accepts: ...'
    >>> unknown_key_message("model.top_k")
    'unknown key model.top_k: it is now model.k'
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import logging
import math
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import (
    ConfigAttributeError,
    ConfigKeyError,
    OmegaConfBaseException,
    ValidationError,
)

from torchrl_options.envs import parse_mode
from torchrl_options.evaluation import load_reference_curves
from torchrl_options.objectives import compile_unavailable_reason

logger = logging.getLogger(__name__)

ALGOS = ("sac", "sac_mer", "soc", "soc_moe", "soc_moe_mer")
GATES = ("topk", "product_key", "softmax")
SHARING = ("components", "options", "none")
REPLAY_KINDS = ("auto", "fine_tuning", "perfect_memory", "reservoir")
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
# keys that moved or took their API argument's name: an override of the old name says where to
RENAMED = {
    "mer.memory_size": "continual.memory_size",
    "model.hidden": "model.num_cells",
    "model.top_k": "model.k",
    "exploration.annealing_frames": "exploration.annealing_num_steps",
    "mer.within_batch_beta": "mer.within_batch_meta_lr",
    "mer.across_batch_gamma": "mer.across_batch_meta_lr",
    "mer.num_batches": "mer.num_inner_batches",
    "mer.batches_per_step": "mer.inner_batch_steps",
    "eval.episodes": "eval.num_episodes",
    "eval.reference_runs": "eval.reference_paths",
}
SEED_MAX = 2**31 - 1  # numpy and dm_control seeds are < 2**32; the recipe adds offsets


class ConfigError(ValueError):
    """A bad recipe configuration; the recipe prints it on one line and exits with code 2."""


@dataclass(frozen=True)
class Interval:
    """A number between ``low`` and ``high`` (``None``: unbounded), finite, ends open or closed."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def accepts(self, value: Any) -> bool:
        if not math.isfinite(value):
            return False
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above and below

    def describe(self, kind: type) -> str:
        if self.high is None:
            if kind is int and self.low == 0 and self.low_open:
                return "a positive integer"
            bound = f"{'>' if self.low_open else '>='} {self.low}"
            return f"an integer {bound}" if kind is int else f"a finite number {bound}"
        opening, closing = "(" if self.low_open else "[", ")" if self.high_open else "]"
        ends = f"{opening}{self.low}, {self.high}{closing}"
        return f"an integer in {ends}" if kind is int else f"in {ends}"


@dataclass(frozen=True)
class OneOf:
    """One of ``values`` (``None`` written ``null``, as in yaml)."""

    values: tuple[Any, ...]

    def accepts(self, value: Any) -> bool:
        return value in self.values

    def describe(self, kind: type) -> str:
        return "one of " + ", ".join("null" if v is None else str(v) for v in self.values)


@dataclass(frozen=True)
class BoolOr:
    """``true``, ``false`` or one of ``words``; like a bool key, no ``1`` or ``"yes"``."""

    words: tuple[str, ...]

    def accepts(self, value: Any) -> bool:
        return isinstance(value, bool) or (isinstance(value, str) and value in self.words)

    def describe(self, kind: type) -> str:
        return "true, false or " + " or ".join(self.words)


POSITIVE = Interval(low=0, low_open=True)
NON_NEGATIVE = Interval(low=0)
UNIT = Interval(low=0, high=1)  # [0, 1]
RATE = Interval(low=0, high=1, low_open=True)  # (0, 1]


def key(check: Interval | OneOf | None = None, *, accepted: str = "", message: str = "") -> Any:
    """A schema field (no default: the yaml has it): ``check`` its range or choices,
    ``accepted`` words for its values (else from its type and check), ``message`` a format
    string (``{key}``, ``{value!r}``, ``{accepted}``) for its error."""
    return field(
        default=MISSING, metadata={"check": check, "accepted": accepted, "message": message}
    )


@dataclass
class EnvConfig:
    """``env.*``: the continual stream (``sequence`` and ``tasks`` from the sequence group)."""

    sequence: str | None = None  # a name; None for a custom task list
    tasks: list[Any] = key(accepted="a list of tasks, e.g. [cartpole-balance]")
    frames_per_task: int = key(POSITIVE)
    frame_skip: int = key(POSITIVE)
    max_episode_steps: int = key(POSITIVE)
    observable_mode: bool = key()
    transition_context: bool = key()


@dataclass
class ModelConfig:
    num_cells: int = key(POSITIVE)
    num_options: int = key(POSITIVE)
    num_experts: int = key(POSITIVE)
    k: int = key(POSITIVE)
    expert_hidden: int = key(POSITIVE)
    gate: str = key(OneOf(GATES))
    sharing: str = key(OneOf(SHARING))
    actor_reads_context: bool = key()


@dataclass
class LossConfig:
    gamma: float = key(UNIT)
    tau: float = key(RATE)
    alpha_init: float = key(POSITIVE)
    fixed_alpha: bool = key()
    termination_reg: float = key(NON_NEGATIVE)
    balancing_coef: float = key(NON_NEGATIVE)


@dataclass
class OptimConfig:
    lr: float = key(POSITIVE)
    batch_size: int = key(POSITIVE)
    updates_per_batch: int = key(NON_NEGATIVE)
    init_random_frames: int = key(NON_NEGATIVE)
    buffer_size: int = key(POSITIVE)
    max_grad_norm: float = key(POSITIVE)
    max_consecutive_skips: int = key(POSITIVE)


@dataclass
class ExplorationConfig:
    eps_init: float = key(UNIT)
    eps_end: float = key(UNIT)
    annealing_num_steps: int = key(POSITIVE)


@dataclass
class MerConfig:
    inner_lr: float = key(POSITIVE)
    within_batch_meta_lr: float = key(RATE)
    across_batch_meta_lr: float = key(RATE)
    num_inner_batches: int = key(POSITIVE)
    inner_batch_steps: int = key(POSITIVE)
    meta_optimizer: str = key(OneOf(("adam", "none")))


@dataclass
class ContinualConfig:
    replay: str = key(OneOf(REPLAY_KINDS))
    memory_size: int = key(POSITIVE)
    reset_optimizer: bool = key()
    reset_alpha: bool = key()
    reset_exploration: bool = key()


@dataclass
class CompileConfig:
    compile: Any = key(BoolOr(("auto",)))  # resolved by compiles()
    compile_mode: str | None = key(OneOf(COMPILE_MODES))
    cudagraphs: bool = key()


@dataclass
class CollectorConfig:
    frames_per_batch: int = key(POSITIVE)
    num_workers: int = key(POSITIVE)
    backend: str = key(OneOf(("local", "ray", "distributed")))
    launcher: str = key(OneOf(("mp", "submitit", "submitit_delayed")))  # DistributedCollector's


@dataclass
class EvalConfig:
    interval_frames: int = key(POSITIVE)
    num_episodes: int = key(POSITIVE)
    video: bool = key()
    reference_paths: list[str] = key(accepted="a list of paths to results.json files")


@dataclass
class LoggerConfig:
    backend: str = key(OneOf(("wandb", "csv", "none")))
    mode: str = key(OneOf(("auto", "online", "offline")))
    project: str = key()
    exp_name: str = key()


@dataclass
class CheckpointConfig:
    interval_frames: int = key(POSITIVE)


@dataclass
class RecipeConfig:
    """The whole config of ``recipes/continual_soc.py``: top-level keys and one node per group."""

    algo: str = key(OneOf(ALGOS), message="unknown algo {value!r}; algo must be {accepted}")
    modular: bool = key()
    seed: int = key(Interval(low=0, high=SEED_MAX))
    device: str = key(accepted="a torch device: cpu, cuda, cuda:1, ...")
    num_threads: int = key(POSITIVE)
    run_dir: str = key(accepted="a directory path")
    resume: bool = key()
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    mer: MerConfig = field(default_factory=MerConfig)
    continual: ContinualConfig = field(default_factory=ContinualConfig)
    compile: CompileConfig = field(default_factory=CompileConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)


# ---------------------------------------------------------------------------------------------


def _fields(node: type) -> dict[str, tuple[dataclasses.Field, Any]]:
    """``{name: (field, type)}`` of a schema dataclass, its annotations resolved."""
    hints = typing.get_type_hints(node)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(node)}


def _lookup(full_key: str) -> tuple[type | None, dataclasses.Field | None, Any]:
    """``(group dataclass, field, type)`` of ``"env.frames_per_task"`` (list indices dropped);
    ``(None, None, None)`` past the schema's dataclasses."""
    node: type | None = RecipeConfig
    found: tuple[dataclasses.Field | None, Any] = (None, None)
    for name in re.sub(r"\[\d+\]", "", full_key).split("."):
        if node is None or name not in _fields(node):
            return None, None, None
        found = _fields(node)[name]
        parent, node = node, found[1] if dataclasses.is_dataclass(found[1]) else None
    return parent, *found


def _optional_of(kind: Any) -> Any:
    """``X`` for ``X | None`` (and ``Optional[X]``), else ``None``."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        (inner,) = [a for a in typing.get_args(kind) if a is not type(None)]
        return inner
    return None


def _describe_type(kind: Any) -> str:
    if _optional_of(kind) is not None:
        return f"{_describe_type(_optional_of(kind))} or null"
    if typing.get_origin(kind) is list:
        return "a list"
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    return names.get(kind, getattr(kind, "__name__", str(kind)))


def accepted_values(full_key: str) -> str:
    """What ``full_key`` accepts, in words: ``"a positive integer"``, ``"in (0, 1]"``, ..."""
    _, schema_field, kind = _lookup(full_key)
    if schema_field is None:
        return "nothing (not a key of the recipe's config)"
    meta = schema_field.metadata
    if meta.get("accepted"):
        return meta["accepted"]
    check = meta.get("check")
    base = _optional_of(kind) or kind
    return check.describe(base) if check is not None else _describe_type(kind)


def bad_value_message(full_key: str, value: Any) -> str:
    """``"<key> must be <accepted values>, got <value>"`` (or the key's own ``message``)."""
    _, schema_field, _ = _lookup(full_key)
    template = (schema_field.metadata.get("message") if schema_field else "") or (
        "{key} must be {accepted}, got {value!r}"
    )
    return template.format(key=full_key, value=value, accepted=accepted_values(full_key))


def unknown_key_message(full_key: str) -> str:
    """An unknown key, the keys its group accepts and the closest one, e.g. for a typo."""
    if full_key in RENAMED:
        return f"unknown key {full_key}: it is now {RENAMED[full_key]}"
    group, _, name = full_key.rpartition(".")
    node = RecipeConfig if not group else _lookup(group)[2]
    if not dataclasses.is_dataclass(node):
        return f"unknown key {full_key}"
    names = list(_fields(node))
    close = difflib.get_close_matches(name, names, n=1)
    prefix = f"{group}." if group else ""
    hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
    return f"unknown key {full_key}{hint}; {group or 'the config'} accepts: {', '.join(names)}"


def _raw_value(cfg: DictConfig, full_key: str) -> Any:
    try:
        value = OmegaConf.select(cfg, full_key, throw_on_missing=False)
    except OmegaConfBaseException:
        return "<unresolvable>"
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value)
    return value


def _first_line(err: OmegaConfBaseException) -> str:
    return (getattr(err, "msg", None) or str(err)).strip().splitlines()[0]


def check_schema(cfg: DictConfig) -> DictConfig:
    """``cfg`` merged into :class:`RecipeConfig`, each key checked on its own.

    Raises :class:`ConfigError` for the first key that is unknown, missing, of the wrong type
    (a bool must be ``true`` / ``false``: no ``1`` or ``"yes"``) or out of its range (numbers
    must also be finite). Returns the typed config (e.g. ``optim.lr=1`` becomes ``1.0``).
    """
    try:
        typed = OmegaConf.merge(OmegaConf.structured(RecipeConfig), cfg)
    except (ConfigKeyError, ConfigAttributeError) as err:
        raise ConfigError(unknown_key_message(err.full_key)) from None
    except ValidationError as err:
        raise ConfigError(bad_value_message(err.full_key, _raw_value(cfg, err.full_key))) from None
    except OmegaConfBaseException as err:
        raise ConfigError(f"{err.full_key}: {_first_line(err)}") from None
    _check_node(RecipeConfig, typed, cfg, "")
    return typed


def _check_node(node: type, typed: DictConfig, raw: DictConfig, prefix: str) -> None:
    for name, (schema_field, kind) in _fields(node).items():
        full_key = prefix + name
        if OmegaConf.is_missing(typed, name):  # never resolves an interpolation (run_dir's)
            raise ConfigError(f"{full_key} is missing: it must be {accepted_values(full_key)}")
        if dataclasses.is_dataclass(kind):
            _check_node(kind, typed[name], raw, full_key + ".")
            continue
        check = schema_field.metadata.get("check")
        if kind is not bool and check is None:
            continue
        try:
            value = typed[name]
        except OmegaConfBaseException as err:  # an interpolation that does not resolve
            raise ConfigError(f"{full_key}: {_first_line(err)}") from None
        if kind is bool and not isinstance(_raw_value(raw, full_key), bool):
            # OmegaConf reads 1, 2 and "yes" as true: a typo of a bool is refused instead
            raise ConfigError(bad_value_message(full_key, _raw_value(raw, full_key)))
        if check is not None and not check.accepts(value):  # the value as given: -1, not -1.0
            raise ConfigError(bad_value_message(full_key, _raw_value(raw, full_key)))


def composition_error_message(err: Exception) -> str:
    """Hydra's own composition error (an unknown key without ``+``, ``sequence=nope``, an
    override it cannot parse) on one line; unknown keys as :func:`unknown_key_message`."""
    cause = err.__cause__
    if isinstance(cause, (ConfigKeyError, ConfigAttributeError)):
        full_key = getattr(cause, "full_key", None)
        if full_key and _lookup(full_key)[1] is None:
            return unknown_key_message(full_key)
    text = str(err).split("Config search path:")[0]
    text = re.sub(r":\s*\n\t", ": ", text)  # "Available options in 'sequence':\n\ta\n\tb"
    text = re.sub(r"\n\t", ", ", text)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if isinstance(cause, OmegaConfBaseException):
        lines.append(_first_line(cause))
    return "; ".join(lines) or type(err).__name__


# --- what the config means beyond single keys (the checks below and the builders use it) -----


def is_option_algo(algo: str) -> bool:
    return algo.startswith("soc")


def uses_mer(algo: str) -> bool:
    return algo.endswith("_mer")


def uses_moe(cfg: DictConfig) -> bool:
    return "moe" in cfg.algo or bool(cfg.modular)


def default_replay_kind(algo: str) -> str:
    """What ``continual.replay=auto`` means: ``reservoir`` for MER algos (their memory),
    ``fine_tuning`` otherwise (Continual World's fine-tuning baseline)."""
    return "reservoir" if uses_mer(algo) else "fine_tuning"


def replay_kind(cfg: DictConfig) -> str:
    """``continual.replay`` with ``auto`` resolved (:func:`default_replay_kind`)."""
    kind = str(cfg.continual.replay)
    return default_replay_kind(cfg.algo) if kind == "auto" else kind


def compiles(cfg: DictConfig) -> bool:
    """``compile.compile`` with ``auto`` resolved: compiled where inductor can build kernels for
    ``cfg.device`` on this machine (a CPU with a C++ compiler and ``Python.h``; CUDA with
    Triton: :func:`~torchrl_options.objectives.compile_unavailable_reason`), else eager."""
    value = cfg.compile.compile
    if value == "auto":
        return compile_unavailable_reason(str(cfg.device)) is None
    return bool(value)


def memory_capacity(cfg: DictConfig) -> int:
    """Transitions the replay memory can hold: the stream for ``perfect_memory``, else the cap."""
    kind = replay_kind(cfg)
    if kind == "reservoir":
        return int(cfg.continual.memory_size)
    if kind == "perfect_memory":
        return stream_frames(cfg)
    return int(cfg.optim.buffer_size)


def stream_frames(cfg: DictConfig) -> int:
    return int(cfg.env.frames_per_task) * len(task_descriptions(cfg))


def task_descriptions(cfg: DictConfig) -> list[Any]:
    """``env.tasks`` as plain Python (str / dict / list), as :func:`parse_mode` takes them."""
    tasks = cfg.env.tasks
    if OmegaConf.is_config(tasks):
        tasks = OmegaConf.to_container(tasks, resolve=True)
    if isinstance(tasks, (str, Mapping)) or not isinstance(tasks, (list, tuple)):
        raise ConfigError(
            f"env.tasks must be a list of tasks, e.g. [cartpole-balance], got {tasks!r}"
        )
    return list(tasks)


# --- the checks of a whole config --------------------------------------------------------------


def validate_config(cfg: DictConfig) -> DictConfig:
    """Raise :class:`ConfigError` naming the first bad key and its accepted values, before any
    training; return ``cfg`` typed by the schema (:class:`RecipeConfig`).

    Each key's type and range: :func:`check_schema`. Here the checks that relate keys, and
    those that read the world: the device, the dm_control tasks (one domain, no repeat) and
    every ``eval.reference_paths`` file (read now, not after the whole run).
    """
    cfg = check_schema(cfg)
    if cfg.modular and not is_option_algo(cfg.algo):
        raise ConfigError(
            f"modular=true needs an option algo (soc, soc_moe, soc_moe_mer), got algo={cfg.algo}"
        )
    if not cfg.model.actor_reads_context and (not cfg.env.transition_context or cfg.modular):
        raise ConfigError(
            "model.actor_reads_context=false hides the transition context from the actor: it "
            "needs env.transition_context=true and modular=false (the modular network's "
            f"components share their first layer), got env.transition_context="
            f"{str(cfg.env.transition_context).lower()} modular={str(cfg.modular).lower()}"
        )
    _check_device(cfg.device)
    names = _check_tasks(cfg)
    workers, per_batch = cfg.collector.num_workers, cfg.collector.frames_per_batch
    if cfg.env.frames_per_task % (per_batch) or per_batch % workers:
        raise ConfigError(
            f"env.frames_per_task={cfg.env.frames_per_task} must be a multiple of collector.frames_per_batch="
            f"{per_batch}, itself a multiple of collector.num_workers={workers}"
        )
    _check_compile(cfg)
    model = cfg.model
    if uses_moe(cfg) and model.gate != "softmax" and model.k > model.num_experts:
        raise ConfigError(
            f"model.k must be in [1, model.num_experts={model.num_experts}], got {model.k}"
        )
    _check_continual(cfg)
    if cfg.exploration.eps_end > cfg.exploration.eps_init:
        raise ConfigError(
            "exploration: need 0 <= eps_end <= eps_init <= 1, got "
            f"eps_init={cfg.exploration.eps_init}, eps_end={cfg.exploration.eps_end}"
        )
    _check_reference_paths(cfg, names)
    return cfg


def _check_device(value: Any) -> None:
    try:
        device = torch.device(str(value))
    except (RuntimeError, TypeError, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"device={value!r} is not a torch device: {reason}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"device={value} but CUDA is not available (torch.cuda.is_available() is False); "
                "use device=cpu"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(
                f"device={value} but only {torch.cuda.device_count()} CUDA device(s) are visible"
            )
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device={value} but MPS is not available; use device=cpu")


def _check_compile(cfg: DictConfig) -> None:
    device = torch.device(str(cfg.device))
    if cfg.compile.cudagraphs and (device.type != "cuda" or uses_mer(cfg.algo)):
        raise ConfigError(
            f"compile.cudagraphs=true needs device=cuda and a plain algo (sac, soc, soc_moe), "
            f"got device={cfg.device} algo={cfg.algo}"
        )
    value = cfg.compile.compile
    reason = compile_unavailable_reason(device) if value is not False else None
    if value is True and reason is not None and device.type == "cpu":
        # else the first update would fail minutes into the run, after the random frames
        # (elsewhere, e.g. on MPS, an explicit true is the user's own try)
        raise ConfigError(
            f"compile.compile=true on device={cfg.device} cannot compile here: {reason}; "
            "or pass compile.compile=false"
        )
    if value == "auto" and reason is not None:
        logger.warning(
            "compile.compile=auto: running eager: %s (compile.compile=false runs eager without "
            "this warning)",
            reason,
        )


def _check_tasks(cfg: DictConfig) -> list[str]:
    """``env.tasks``'s mode names: parsed, none repeated, all of one dm_control domain."""
    tasks = task_descriptions(cfg)
    if not tasks:
        raise ConfigError("env.tasks must list at least one task, e.g. [cartpole-balance]")
    try:
        modes = [parse_mode(task) for task in tasks]
    except (ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"env.tasks: {err}") from None
    names = [mode.name for mode in modes]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        # compared by mode name: two spellings of one mode are one task
        raise ConfigError(
            f"env.tasks must not repeat a task (one pass, never revisited), got {names}; "
            f"repeated: {repeated}"
        )
    domains = sorted({mode.domain for mode in modes})
    if len(domains) > 1:
        # else the hidden-mode env refuses them at its construction, with a traceback
        raise ConfigError(
            f"env.tasks must all be tasks of one dm_control domain (one env, one observation "
            f"and action space), got the domains {domains} in {names}"
        )
    return names


def _check_continual(cfg: DictConfig) -> None:
    continual = cfg.continual
    memory = continual.memory_size
    if continual.reset_optimizer and cfg.compile.cudagraphs:
        raise ConfigError(
            "continual.reset_optimizer=true clears the optimizer state that compile.cudagraphs=true "
            "captured; use one or the other"
        )
    if continual.reset_exploration and not is_option_algo(cfg.algo):
        raise ConfigError(
            f"continual.reset_exploration=true resets the epsilon of the option selector, which "
            f"algo={cfg.algo} does not have: use it with soc, soc_moe or soc_moe_mer "
            "(sac's exploration is its entropy: continual.reset_alpha)"
        )
    kind = replay_kind(cfg)
    if kind == "fine_tuning" and uses_mer(cfg.algo):
        raise ConfigError(
            f"continual.replay=fine_tuning empties the replay at each task change, but {cfg.algo} "
            "replays memories of past tasks: use reservoir (its default) or perfect_memory"
        )
    stream = stream_frames(cfg)
    if kind == "perfect_memory" and not uses_mer(cfg.algo) and cfg.optim.buffer_size < stream:
        raise ConfigError(
            f"continual.replay=perfect_memory keeps the whole stream ({stream} frames), but "
            f"optim.buffer_size={cfg.optim.buffer_size} is smaller; raise it to >= {stream}"
        )
    batch = cfg.optim.batch_size
    capacity_key = {"reservoir": "continual.memory_size", "fine_tuning": "optim.buffer_size"}
    if kind in capacity_key and memory_capacity(cfg) < batch:
        raise ConfigError(
            f"{capacity_key[kind]}={memory_capacity(cfg)} must be >= optim.batch_size={batch}: "
            f"the {kind} replay of {cfg.algo} samples batches of optim.batch_size from it"
        )
    if kind == "reservoir" and memory >= stream:
        logger.warning(
            "continual.memory_size=%d holds the whole stream (%d frames): the reservoir is a "
            "perfect memory",
            memory,
            stream,
        )


def _check_reference_paths(cfg: DictConfig, names: list[str]) -> None:
    """Reads every ``eval.reference_paths`` file as the results will (``load_reference_curves``)."""
    for index, path in enumerate(cfg.eval.reference_paths):
        label = f"eval.reference_paths[{index}]={path!r}"
        try:
            ((task, (frames, _)),) = load_reference_curves([str(path)], []).items()
        except OSError as err:
            reason = err.strerror or type(err).__name__
        except json.JSONDecodeError as err:
            reason = f"not JSON ({err.msg}, line {err.lineno})"
        except KeyError as err:
            reason = f"no key {err} (a results.json holds tasks, curves and config)"
        except (IndexError, TypeError, ValueError, AttributeError) as err:
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        else:
            if frames.size:
                if task not in names:
                    logger.warning("%s is a run of %s, not one of env.tasks %s", label, task, names)
                continue
            reason = f"its curve of {task} holds no evaluation during that task"
        raise ConfigError(f"{label} must be a readable results.json of a single-task run: {reason}")
