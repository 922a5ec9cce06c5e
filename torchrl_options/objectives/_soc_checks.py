"""Constructor and value-estimator argument checks of :class:`SoftOptionCriticLoss`.

Each raises ``ValueError`` naming the argument and the accepted values. Private module of
``torchrl_options.objectives.soc_loss``.
"""

from __future__ import annotations

from numbers import Number

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data.tensor_specs import Composite, TensorSpec

from torchrl_options._specs import check_positive_int

__all__ = [
    "check_arguments",
    "check_gamma",
    "missing_in_keys",
    "parse_epsilon",
    "resolve_target_entropy",
    "value_estimator_keys",
]


def check_arguments(
    *,
    num_options: int,
    num_qvalue_nets: int,
    loss_function: str,
    reduction: str,
    alpha_init: float,
    balancing_coef: float,
    termination_reg: float,
) -> None:
    """Raises ``ValueError`` naming the bad constructor argument and the accepted values."""
    check_positive_int("num_options", num_options)
    check_positive_int("num_qvalue_nets", num_qvalue_nets)
    if loss_function not in ("l2", "smooth_l1", "l1"):
        raise ValueError(f"loss_function must be 'l2', 'smooth_l1' or 'l1', got {loss_function!r}.")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}.")
    if not isinstance(alpha_init, Number) or alpha_init <= 0:
        raise ValueError(f"alpha_init must be a float > 0, got {alpha_init!r}.")
    if not isinstance(balancing_coef, Number) or balancing_coef < 0:
        raise ValueError(f"balancing_coef must be a float >= 0, got {balancing_coef!r}.")
    # xi of eq. 17 is a margin added to the advantage so that options last (DESIGN.md §4):
    # a negative margin would reward terminating, a NaN would poison every termination gradient.
    if (
        not isinstance(termination_reg, Number)
        or isinstance(termination_reg, bool)
        or not termination_reg >= 0
        or termination_reg == float("inf")
    ):
        raise ValueError(f"termination_reg must be a finite float >= 0, got {termination_reg!r}.")


def check_gamma(gamma) -> float:
    """Returns ``gamma`` as a float if it is a number (or one-element tensor) in [0, 1], else
    raises naming it."""
    if isinstance(gamma, Tensor) and gamma.numel() == 1:
        value = float(gamma)
    elif isinstance(gamma, Number) and not isinstance(gamma, bool):
        value = float(gamma)
    else:
        raise ValueError(f"gamma must be a float in [0, 1], got {gamma!r}.")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"gamma must be a float in [0, 1], got {gamma!r}.")
    return value


def parse_epsilon(value) -> tuple[float | None, object | None]:
    """``(fixed_value, None)`` for a float in [0, 1], ``(None, source)`` for an object whose
    ``eps`` tensor is read live (e.g. TorchRL's ``EGreedyModule`` / ``OptionSelector``)."""
    is_number = isinstance(value, Number) and not isinstance(value, bool)
    if is_number or (isinstance(value, Tensor) and value.numel() == 1):
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {value}.")
        return value, None
    if isinstance(getattr(value, "eps", None), Tensor):
        return None, value
    raise ValueError(
        "epsilon must be a float in [0, 1] or an object with an `eps` tensor "
        f"(e.g. EGreedyModule), got {value!r}."
    )


def resolve_target_entropy(
    target_entropy: float | str,
    action_spec: TensorSpec | None,
    actor: nn.Module,
    action_key: NestedKey,
) -> float:
    """A float, or ``"auto"``: ``-action_dim`` from ``action_spec`` or the actor's spec (as SACLoss)."""
    if isinstance(target_entropy, Number) and not isinstance(target_entropy, bool):
        return float(target_entropy)
    if target_entropy != "auto":
        raise ValueError(f"target_entropy must be a float or 'auto', got {target_entropy!r}.")
    spec = action_spec if action_spec is not None else getattr(actor, "spec", None)
    container_shape = torch.Size([])
    if isinstance(spec, Composite):
        container_shape = spec.shape
        spec = spec.get(action_key, None)
    if spec is None:
        raise ValueError(
            "target_entropy='auto' needs the action spec: pass action_spec or a float target_entropy."
        )
    return -float(spec.shape[len(container_shape) :].numel())


def missing_in_keys(tensordict: TensorDictBase, in_keys, tensor_keys) -> list[NestedKey]:
    """The ``in_keys`` that ``tensordict`` lacks (one pass over them). ``("next", terminated)``
    is optional where ``("next", done)`` is there: the loss falls back to ``done``."""
    missing = [key for key in in_keys if tensordict.get(key, None) is None]
    optional = ("next", tensor_keys.terminated)
    if optional in missing and ("next", tensor_keys.done) not in missing:
        missing.remove(optional)
    return missing


def value_estimator_keys(tensor_keys) -> dict[str, NestedKey]:
    """The value estimator's ``reward`` / ``done`` / ``terminated`` keys, from the loss's."""
    return {
        "reward": tensor_keys.reward,
        "done": tensor_keys.done,
        "terminated": tensor_keys.terminated,
    }
