"""Construction helpers of ``SoftOptionCriticLoss``: argument checks, the epsilon source,
critic ensembles that keep the passed module live, the SAC-style automatic target entropy, and
the key plumbing (``in_keys``, ``out_keys``, the value estimator's keys).

``LossModule.convert_to_functional(module, expand_dim=N)`` stacks ``N`` freshly resampled
copies of the module's parameters, so the module the user passed (which the option selector
acts with) would never be trained. Here member 0 starts from the module's own initialisation
and the module's tensors are then pointed at member 0's storage.
"""

from __future__ import annotations

from numbers import Number

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data.tensor_specs import Composite, TensorSpec

from torchrl_options.modules._specs import check_positive_int

__all__ = [
    "check_arguments",
    "parse_epsilon",
    "init_first_member",
    "bind_first_member",
    "setup_first_member",
    "bind_first_members",
    "resolve_target_entropy",
    "OUT_KEYS",
    "loss_in_keys",
    "value_estimator_keys",
]

_LOSSES = ("loss_intra_qvalue", "loss_inter_qvalue", "loss_actor", "loss_termination", "loss_alpha")
_DIAGNOSTICS = ("alpha", "entropy", "epsilon", "termination_prob_mean", "option_value_mean")
OUT_KEYS = (
    *_LOSSES,
    "loss_balancing",
    *_DIAGNOSTICS,
    "intra_option_value_mean",
    "option_advantage_mean",
)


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
    if not isinstance(termination_reg, Number):
        raise ValueError(f"termination_reg must be a float, got {termination_reg!r}.")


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


def init_first_member(
    module: nn.Module, params: TensorDictBase, targets: TensorDictBase, shared: set
) -> list[NestedKey]:
    """Copies ``module``'s own values into member 0 of ``params`` and ``targets``.

    Tensors in ``shared`` (parameters of the actor or termination network) are left to
    ``convert_to_functional``. Returns the keys that belong to the critic alone.
    """
    own = []
    with torch.no_grad():
        for key, value in TensorDict.from_module(module).items(True, True):
            if value in shared:
                continue
            own.append(key)
            if isinstance(params.get(key), nn.Parameter):
                params.get(key).data[0].copy_(value)
                targets.get(key).data[0].copy_(value)
    return own


def bind_first_member(module: nn.Module, params: TensorDictBase, keys: list[NestedKey]) -> None:
    """Points ``module``'s own tensors at ensemble member 0 of ``params`` (shared storage)."""
    for key in keys:
        *path, leaf = key if isinstance(key, tuple) else (key,)
        owner = module
        for part in path:
            owner = getattr(owner, part)
        member0 = params.get(key).data[0]
        if leaf in owner._parameters:
            owner._parameters[leaf] = nn.Parameter(
                member0, requires_grad=owner._parameters[leaf].requires_grad
            )
        else:
            owner._buffers[leaf] = member0


def setup_first_member(loss: nn.Module, name: str, module: nn.Module, shared: set) -> None:
    """:func:`init_first_member` for the critic ``module`` that ``loss.convert_to_functional``
    stored as ``name``; its own keys are kept for :func:`bind_first_members`."""
    keys = init_first_member(
        module,
        getattr(loss, name + "_params"),
        loss._modules["target_" + name + "_params"],
        shared,
    )  # (not getattr for the targets: that would warn "no updater")
    loss.__dict__.setdefault("_first_member_keys", {})[name] = keys


def bind_first_members(loss: nn.Module) -> None:
    """:func:`bind_first_member` for every critic set up by :func:`setup_first_member`."""
    for name, keys in loss.__dict__["_first_member_keys"].items():
        bind_first_member(getattr(loss, name), getattr(loss, name + "_params"), keys)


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


def loss_in_keys(
    tensor_keys,
    actor: nn.Module,
    intra_critic: nn.Module,
    inter_critic: nn.Module,
    termination: nn.Module,
) -> list[NestedKey]:
    """Every key ``forward`` reads, without duplicates: the loss's own keys and the networks'
    ``in_keys`` (the inter-option critic and termination network also under ``"next"``)."""
    next_in = [*inter_critic.in_keys, *termination.in_keys]
    in_keys = [
        tensor_keys.action,
        tensor_keys.option,
        ("next", tensor_keys.reward),
        ("next", tensor_keys.done),
        ("next", tensor_keys.terminated),
        *actor.in_keys,
        *intra_critic.in_keys,
        *inter_critic.in_keys,
        *[("next", key) for key in next_in],
    ]
    return list(dict.fromkeys(in_keys))


def value_estimator_keys(tensor_keys) -> dict[str, NestedKey]:
    """The value estimator's ``reward`` / ``done`` / ``terminated`` keys, from the loss's."""
    return {
        "reward": tensor_keys.reward,
        "done": tensor_keys.done,
        "terminated": tensor_keys.terminated,
    }
