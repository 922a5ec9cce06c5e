"""Critic ensembles whose member 0 is the module the user passed, shared tensors kept live.

``LossModule.convert_to_functional(module, expand_dim=N)`` stacks ``N`` freshly resampled
copies of the module's parameters, so the module the user passed (which the option selector
acts with) would never be trained. :class:`LiveCriticEnsembles` (a mixin of
:class:`~torchrl_options.objectives.SoftOptionCriticLoss`) starts member 0 from the module's
own initialisation and points the module's tensors at member 0's storage.

Tensors a critic shares with the actor or the termination network (the expert banks and gate
tensors of the modular option-critic network, paper §4.3) are never copied: every ensemble
member reads the live tensor (:class:`SharedTensor`), so the critic the collector acts with is
exactly the loss's first member whatever the number of updates. Private module.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_options.modules import MixtureOfExperts

__all__ = ["LiveCriticEnsembles", "SharedTensor", "find_shared_tensors"]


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


def _init_first_member(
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


def _bind_first_member(module: nn.Module, params: TensorDictBase, keys: list[NestedKey]) -> None:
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


class LiveCriticEnsembles:
    """Mixin of a ``LossModule`` whose critic ensembles come from ``convert_to_functional``:
    member 0 is the passed module (live), shared tensors are the source's live tensors.

    The loss calls :meth:`_setup_first_member` after each critic's ``convert_to_functional``,
    then :meth:`_bind_first_members` (again after every device or dtype move) and
    :meth:`_register_shared_state_dict_hooks`; it keeps ``self.__dict__["_shared_tensors"]``
    (critic name -> list of :class:`SharedTensor`).
    """

    def _setup_first_member(self, name: str, module: nn.Module, shared: set) -> None:
        """:func:`_init_first_member` for the critic ``module`` that ``convert_to_functional``
        stored as ``name``; its own keys are kept for :meth:`_bind_first_members`."""
        keys = _init_first_member(
            module,
            getattr(self, name + "_params"),
            self._modules["target_" + name + "_params"],
            shared,
        )  # (not getattr for the targets: that would warn "no updater")
        self.__dict__.setdefault("_first_member_keys", {})[name] = keys

    def _bind_first_members(self) -> None:
        """:func:`_bind_first_member` for every critic set up by :meth:`_setup_first_member`,
        and :meth:`_bind_shared_tensors` for its shared tensors."""
        for name, keys in self.__dict__["_first_member_keys"].items():
            _bind_first_member(getattr(self, name), getattr(self, name + "_params"), keys)
            if name in self.__dict__.get("_shared_tensors", {}):
                self._bind_shared_tensors(name)

    def _bind_shared_tensors(self, name: str) -> None:
        """Points the shared entries of ``<name>_params`` at the live source tensors again
        (expanded views, no copy): after a device or dtype move they would be stale copies, and
        ``SoftUpdate`` moves the target of a shared tensor towards these entries."""
        params = getattr(self, name + "_params")
        for shared in self.__dict__["_shared_tensors"][name]:
            live = getattr(self, shared.source).get(shared.source_key)
            view = live.data.expand(params.shape[0], *live.shape)
            # A leaf that requires grad (a buffer, not a parameter: no optimizer sees it, and no
            # forward differentiates through it): SoftUpdate only moves the targets of sources
            # that require grad, and the shared tensors' targets must move too.
            params.set(shared.key, view.requires_grad_(live.requires_grad))

    def _online_critic_params(self, name: str) -> TensorDictBase:
        """The parameters of the online critic ensemble ``name`` for a forward that is trained.

        Without shared tensors these are ``<name>_params`` themselves. Shared tensors enter as
        expansions of the live tensor over the ensemble dim, with gradient where the critic
        trains them (:class:`SharedTensor`) and detached elsewhere.
        """
        params = getattr(self, name + "_params")
        shared_tensors = self.__dict__["_shared_tensors"][name]
        if not shared_tensors:
            return params
        out = params.exclude(*[shared.key for shared in shared_tensors])
        for shared in shared_tensors:
            live = getattr(self, shared.source).get(shared.source_key)
            if not shared.trained_by_critic:
                live = live.detach()
            out.set(shared.key, live.expand(params.shape[0], *live.shape))
        return out

    def _shared_state_dict_keys(self, prefix: str = "") -> set[str]:
        """The state-dict keys of the shared entries of the critics' parameters: views of the
        actor's / termination network's tensors, saved under those (see
        :meth:`_register_shared_state_dict_hooks`)."""
        keys = set()
        for name, shared_tensors in self.__dict__.get("_shared_tensors", {}).items():
            for shared in shared_tensors:
                key = shared.key if isinstance(shared.key, tuple) else (shared.key,)
                keys.add(prefix + ".".join((name + "_params", *key)))
        return keys

    def _register_shared_state_dict_hooks(self) -> None:
        """Keeps the shared entries out of ``state_dict()`` and ``load_state_dict``.

        They are expanded views of tensors that the state dict already holds under the actor's
        or the termination network's parameters; loading into an expanded view is impossible
        (one memory location per ensemble member) and, after loading the source, unnecessary.
        """

        def drop_on_save(module, state_dict, prefix, local_metadata):
            for key in module._shared_state_dict_keys(prefix):
                state_dict.pop(key, None)

        def drop_on_load(module, state_dict, prefix, *args):
            for key in module._shared_state_dict_keys(prefix):
                state_dict.pop(key, None)  # checkpoints written before they were left out

        def not_missing(module, incompatible_keys):
            shared = module._shared_state_dict_keys()
            missing = incompatible_keys.missing_keys
            missing[:] = [key for key in missing if not any(key.endswith(s) for s in shared)]

        self.register_state_dict_post_hook(drop_on_save)
        self.register_load_state_dict_pre_hook(drop_on_load)
        self.register_load_state_dict_post_hook(not_missing)
