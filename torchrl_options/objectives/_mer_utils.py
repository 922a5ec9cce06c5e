"""Helpers of ``MetaExperienceReplay``: constructor checks (the meta-optimizer's included), flat
gradient algebra, and the per-update diagnostics accumulator behind the TensorDict that
:meth:`update` returns.

Private: these are implementation details of :mod:`torchrl_options.objectives.mer`, kept apart
so that the updater's module reads as the algorithm; nothing here is public API.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "check_arguments",
    "build_meta_optimizer",
    "MetaOptimizerFactory",
    "flatten",
    "global_norm",
    "cosine",
    "UpdateLog",
]

_POSITIONS = ("first", "last", "random")
_OBJECTIVES = ("reptile", "gradient_alignment")


def global_norm(tensors: list[torch.Tensor]) -> torch.Tensor:
    """L2 norm of a list of tensors, as if concatenated: one foreach kernel, no Python loop."""
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(tensors)))


def flatten(tensors: list[torch.Tensor]) -> torch.Tensor:
    """The tensors of a list as one flat vector (one copy; differentiable).

    Dot products of parameter-shaped lists go through it: one concatenation per list and one
    ``dot``, instead of two ops per tensor (three times slower for the recipe's ~25 tensors).
    """
    return torch.cat([t.reshape(-1) for t in tensors])


def cosine(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of two flat vectors (e.g. :func:`flatten` of two gradient lists)."""
    norm = torch.linalg.vector_norm(x) * torch.linalg.vector_norm(y)
    return torch.dot(x, y) / norm.clamp_min(1e-12)


def _check(condition: bool, name: str, accepted: str, value: object) -> None:
    if not condition:
        raise ValueError(f"{name} must be {accepted}, got {value!r}.")


def check_arguments(
    *,
    inner_lr: float,
    within_batch_meta_lr: float,
    across_batch_meta_lr: float,
    num_inner_batches: int,
    inner_batch_steps: int,
    min_memory_size: int,
    memory_batch_size: int | None,
    current_batch_position: str,
    meta_objective: str,
    alignment_coef: float,
    max_grad_norm: float | None,
) -> None:
    """Raises ``ValueError`` naming the bad constructor argument and the accepted values."""
    _check(inner_lr > 0, "inner_lr", "> 0", inner_lr)
    _check(0 < within_batch_meta_lr <= 1, "within_batch_meta_lr", "in (0, 1]", within_batch_meta_lr)
    _check(0 < across_batch_meta_lr <= 1, "across_batch_meta_lr", "in (0, 1]", across_batch_meta_lr)
    for name, value in (
        ("num_inner_batches", num_inner_batches),
        ("inner_batch_steps", inner_batch_steps),
        ("min_memory_size", min_memory_size),
    ):
        _check(isinstance(value, int) and value >= 1, name, "an int >= 1", value)
    _check(
        memory_batch_size is None or memory_batch_size >= 1,
        "memory_batch_size",
        ">= 1 or None",
        memory_batch_size,
    )
    _check(
        current_batch_position in _POSITIONS,
        "current_batch_position",
        f"one of {_POSITIONS}",
        current_batch_position,
    )
    _check(meta_objective in _OBJECTIVES, "meta_objective", f"one of {_OBJECTIVES}", meta_objective)
    _check(
        alignment_coef >= 0 and (not alignment_coef or meta_objective == "gradient_alignment"),
        "alignment_coef",
        ">= 0 and is only used with meta_objective='gradient_alignment'",
        alignment_coef,
    )
    _check(
        max_grad_norm is None or max_grad_norm > 0,
        "max_grad_norm",
        "> 0 or None",
        max_grad_norm,
    )


_META_OPTIMIZER_ACCEPTED = (
    "None, a torch.optim.Optimizer over MER's parameters, or a callable mapping MER's "
    "parameters to one (e.g. `lambda params: torch.optim.Adam(params, lr=3e-4)`)"
)


MetaOptimizerFactory = Callable[[list[torch.Tensor]], torch.optim.Optimizer]


def build_meta_optimizer(
    meta_optimizer: torch.optim.Optimizer | MetaOptimizerFactory | None,
    params: Sequence[torch.Tensor],
) -> torch.optim.Optimizer | None:
    """The outer optimiser of ``MetaExperienceReplay``, checked against its ``params``.

    ``meta_optimizer`` is ``None``, an optimizer instance, or a factory called once with the
    list ``params``. The optimizer must hold every tensor of ``params`` and no other tensor
    that requires grad (MER gives gradients to ``params`` only).

    Raises:
        TypeError: ``meta_optimizer`` (or what the factory returns) is not an optimizer.
        ValueError: the optimizer misses some of ``params`` or holds other trainable tensors.
    """
    if meta_optimizer is None:
        return None
    if isinstance(meta_optimizer, torch.optim.Optimizer):
        optimizer = meta_optimizer
    elif callable(meta_optimizer):
        optimizer = meta_optimizer(list(params))
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(
                "meta_optimizer: the factory must return a torch.optim.Optimizer, got "
                f"{type(optimizer).__name__}."
            )
    else:
        raise TypeError(
            f"meta_optimizer must be {_META_OPTIMIZER_ACCEPTED}, got {type(meta_optimizer).__name__}."
        )
    held = [p for group in optimizer.param_groups for p in group["params"]]
    held_ids = {id(p) for p in held}
    own_ids = {id(p) for p in params}
    missing = sum(id(p) not in held_ids for p in params)
    others = sum(id(p) not in own_ids and p.requires_grad for p in held)
    if missing or others:
        raise ValueError(
            f"meta_optimizer must optimise exactly the {len(params)} MER parameters "
            f"(mer.params): {missing} are missing and {others} other trainable tensors are "
            "held. Build it from mer.params, or pass a factory "
            "`meta_optimizer=lambda params: torch.optim.Adam(params, lr=...)`."
        )
    return optimizer


class UpdateLog:
    """Accumulates detached scalars over the inner steps of one update."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.num_steps = 0
        self.current: list[torch.Tensor] = []
        self.memory: list[torch.Tensor] = []
        self.cosines: list[torch.Tensor] = []
        self.dots: list[torch.Tensor] = []
        self.alignment_dots: list[torch.Tensor] = []
        self.num_memory_batches = 0
        self.skipped_steps = 0  # inner SGD steps not applied: non-finite loss or gradient
        self.update_skipped = False  # the whole update undone (θ restored to θ₀)

    def add(self, out: TensorDictBase, total: torch.Tensor, is_current: bool) -> None:
        self.num_steps += 1
        (self.current if is_current else self.memory).append(total.detach())
        for key, value in out.items():
            if (
                isinstance(key, str)
                and isinstance(value, torch.Tensor)
                and value.numel() == 1
                and value.is_floating_point()
            ):
                value = value.detach().reshape(())
                self.sums[key] = self.sums[key] + value if key in self.sums else value

    def add_alignment(self, current: torch.Tensor, memory: torch.Tensor) -> None:
        """Records the cosine and dot of two :func:`flatten`-ed gradients."""
        current, memory = current.detach(), memory.detach()
        self.cosines.append(cosine(current, memory))
        self.dots.append(torch.dot(current, memory))

    def result(self, step_norm: torch.Tensor) -> TensorDictBase:
        def mean(values: list[torch.Tensor]) -> torch.Tensor:
            return torch.stack(values).mean() if values else torch.tensor(math.nan)

        out = {key: value / self.num_steps for key, value in self.sums.items()}
        out.update(
            current_loss=mean(self.current),
            memory_loss=mean(self.memory),
            grad_cosine=mean(self.cosines),
            grad_dot=mean(self.dots),
            alignment_dot=mean(self.alignment_dots),
            num_memory_batches=torch.tensor(self.num_memory_batches),
            num_inner_steps=torch.tensor(self.num_steps),
            meta_step_norm=step_norm.detach(),
            skipped_inner_steps=torch.tensor(float(self.skipped_steps)),
            update_skipped=torch.tensor(float(self.update_skipped)),
        )
        return TensorDict(out, batch_size=[])
