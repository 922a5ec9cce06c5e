"""Construction helpers of ``SoftOptionCriticLoss``: argument checks, the epsilon source,
critic ensembles that keep the passed module live, the SAC-style automatic target entropy, and
the key plumbing (``in_keys``, ``out_keys``, the value estimator's keys).

``LossModule.convert_to_functional(module, expand_dim=N)`` stacks ``N`` freshly resampled
copies of the module's parameters, so the module the user passed (which the option selector
acts with) would never be trained. Here member 0 starts from the module's own initialisation
and the module's tensors are then pointed at member 0's storage.

Tensors a critic shares with the actor or the termination network (the expert banks and gate
tensors of the modular option critic, paper §4.3) are never copied: every ensemble member
reads the live tensor (:class:`SharedTensor`), so the critic the collector acts with is
exactly the loss's first member whatever the number of updates.
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Number

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data.tensor_specs import Composite, TensorSpec

from torchrl_options._specs import check_positive_int
from torchrl_options.modules import MixtureOfExperts

__all__ = [
    "check_arguments",
    "check_gamma",
    "parse_epsilon",
    "init_first_member",
    "bind_first_member",
    "setup_first_member",
    "bind_first_members",
    "SharedTensor",
    "find_shared_tensors",
    "bind_shared_tensors",
    "online_critic_params",
    "register_shared_state_dict_hooks",
    "resolve_target_entropy",
    "OUT_KEYS",
    "loss_in_keys",
    "value_estimator_keys",
    "missing_in_keys",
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
    """:func:`bind_first_member` for every critic set up by :func:`setup_first_member`, and
    :func:`bind_shared_tensors` for its shared tensors."""
    for name, keys in loss.__dict__["_first_member_keys"].items():
        bind_first_member(getattr(loss, name), getattr(loss, name + "_params"), keys)
        if name in loss.__dict__.get("_shared_tensors", {}):
            bind_shared_tensors(loss, name)


@dataclass(frozen=True)
class SharedTensor:
    """A critic tensor that is a tensor of the actor or the termination network.

    Attributes:
        key: its key in the critic's parameters.
        source: ``"actor_network_params"`` or ``"termination_network_params"``.
        source_key: its key there.
        trained_by_critic: whether the critic's loss reaches it (``separate_losses=False``, or
            a MoE gate tensor, whose rows each route one component: the critic's forward only
            reaches its own rows).
    """

    key: NestedKey
    source: str
    source_key: NestedKey
    trained_by_critic: bool


def find_shared_tensors(
    critic: nn.Module, sources: dict[str, nn.Module], separate_losses: bool
) -> list[SharedTensor]:
    """The tensors of ``critic`` that belong to one of ``sources`` (name -> module)."""
    owners = {}
    for source, module in sources.items():
        for key, value in TensorDict.from_module(module).items(True, True):
            owners.setdefault(id(value), (source, key))
    gate_tensors = {
        id(p)
        for m in critic.modules()
        if isinstance(m, MixtureOfExperts)
        for p in m.gate.parameters()
    }
    shared = []
    for key, value in TensorDict.from_module(critic).items(True, True):
        if id(value) in owners:
            source, source_key = owners[id(value)]
            trained = not separate_losses or id(value) in gate_tensors
            shared.append(SharedTensor(key, source, source_key, trained))
    return shared


def bind_shared_tensors(loss: nn.Module, name: str) -> None:
    """Points the shared entries of ``loss.<name>_params`` at the live source tensors again
    (expanded views, no copy): after a device or dtype move they would be stale copies, and
    ``SoftUpdate`` moves the target of a shared tensor towards these entries."""
    params = getattr(loss, name + "_params")
    for shared in loss.__dict__["_shared_tensors"][name]:
        live = getattr(loss, shared.source).get(shared.source_key)
        view = live.data.expand(params.shape[0], *live.shape)
        # A leaf that requires grad (a buffer, not a parameter: no optimizer sees it, and no
        # forward differentiates through it): SoftUpdate only moves the targets of sources that
        # require grad, and the shared tensors' targets must move too.
        params.set(shared.key, view.requires_grad_(live.requires_grad))


def shared_state_dict_keys(loss: nn.Module, prefix: str = "") -> set[str]:
    """The state-dict keys of the shared entries of the critics' parameters: views of the
    actor's / termination network's tensors, saved under those (see
    :func:`register_shared_state_dict_hooks`)."""
    keys = set()
    for name, shared_tensors in loss.__dict__.get("_shared_tensors", {}).items():
        for shared in shared_tensors:
            key = shared.key if isinstance(shared.key, tuple) else (shared.key,)
            keys.add(prefix + ".".join((name + "_params", *key)))
    return keys


def register_shared_state_dict_hooks(loss: nn.Module) -> None:
    """Keeps the shared entries out of ``loss.state_dict()`` and ``load_state_dict``.

    They are expanded views of tensors that the state dict already holds under the actor's or
    the termination network's parameters; loading into an expanded view is impossible (one
    memory location per ensemble member) and, after loading the source, unnecessary.
    """

    def drop_on_save(module, state_dict, prefix, local_metadata):
        for key in shared_state_dict_keys(module, prefix):
            state_dict.pop(key, None)

    def drop_on_load(module, state_dict, prefix, *args):
        for key in shared_state_dict_keys(module, prefix):
            state_dict.pop(key, None)  # checkpoints written before they were left out

    def not_missing(module, incompatible_keys):
        shared = shared_state_dict_keys(module)
        missing = incompatible_keys.missing_keys
        missing[:] = [key for key in missing if not any(key.endswith(s) for s in shared)]

    loss.register_state_dict_post_hook(drop_on_save)
    loss.register_load_state_dict_pre_hook(drop_on_load)
    loss.register_load_state_dict_post_hook(not_missing)


def online_critic_params(loss: nn.Module, name: str) -> TensorDictBase:
    """The parameters of the online critic ensemble ``name`` for a forward that is trained.

    Without shared tensors these are ``loss.<name>_params`` themselves. Shared tensors enter
    as expansions of the live tensor over the ensemble dim, with gradient where the critic
    trains them (:class:`SharedTensor`) and detached elsewhere.
    """
    params = getattr(loss, name + "_params")
    shared_tensors = loss.__dict__["_shared_tensors"][name]
    if not shared_tensors:
        return params
    out = params.exclude(*[shared.key for shared in shared_tensors])
    for shared in shared_tensors:
        live = getattr(loss, shared.source).get(shared.source_key)
        if not shared.trained_by_critic:
            live = live.detach()
        out.set(shared.key, live.expand(params.shape[0], *live.shape))
    return out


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
