"""A policy compiled once for every input a collector or an evaluation rollout gives it.

TorchRL's ``Collector(compile_policy=...)`` compiles the policy's call on the collector's
carrier, whose keys change during the first steps (the reset output, then the step's), and an
evaluation rollout passes tensordicts with other keys again: dynamo guards on the key count and
compiles a graph per variant (four for the default recipe's option policy, about 5 s each on
a CPU, all before the first update). :class:`CompiledPolicy` compiles the policy on
``tensordict.select(*policy.in_keys)`` without device and dim names, so one graph per
exploration mode serves every caller, and writes the policy's ``out_keys`` back.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_options._compile import compile_kwargs, uniform_tensordict

__all__ = ["CompiledPolicy"]


class CompiledPolicy(TensorDictModuleBase):
    """``policy`` run through ``torch.compile`` on its ``in_keys`` only; writes its ``out_keys``.

    Pass it as the collector's policy (with ``compile_policy`` left off) and to evaluation
    rollouts: the compiled graph sees the same key set, device attribute and dim names whatever
    tensordict the caller holds, so it compiles once per exploration mode (``RANDOM`` for
    collection, ``DETERMINISTIC`` for evaluation: dynamo guards on the mode the modules read).
    The policy compiles on the first call, so a ``CompiledPolicy`` pickles (multi-process
    collectors send it to their workers, which compile their own). Its parameters are the
    policy's: ``state_dict`` and weight updates go through to it.

    Args:
        policy: a ``TensorDictModuleBase`` with ``in_keys`` and ``out_keys`` (every key it
            reads must be in ``in_keys``: the compiled call sees nothing else).
        compile: ``True`` (``torch.compile`` defaults) or a dict of ``torch.compile`` kwargs
            (e.g. ``{"backend": "aot_eager"}``); see
            :func:`~torchrl_options.objectives.compile_kwargs`.
        compile_mode: ``torch.compile``'s ``mode`` (``None``, ``"reduce-overhead"``, ...).
            On a CPU inductor builds the graph with a C++ wrapper
            (:func:`~torchrl_options.objectives.default_inductor_options`; pass
            ``compile={"options": {"cpp_wrapper": False}}`` for its Python wrapper).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_options.modules import CompiledPolicy, make_option_agent
        >>> agent = make_option_agent(5, Bounded(-1.0, 1.0, shape=(1,)), 2, num_cells=16)
        >>> policy = CompiledPolicy(agent.policy, compile={"backend": "eager"})
        >>> td = TensorDict(observation=torch.randn(3, 5), option=torch.zeros(3, dtype=torch.long),
        ...                 is_init=torch.ones(3, 1, dtype=torch.bool), batch_size=[3])
        >>> td["index"] = torch.arange(3)  # a key the policy does not read: never compiled on
        >>> policy(td)["action"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        compile: bool | dict[str, Any] = True,
        compile_mode: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(
                f"policy must be a tensordict.nn.TensorDictModuleBase, got {type(policy).__name__}."
            )
        kwargs = compile_kwargs(compile, compile_mode, module=policy)
        if kwargs is None:
            raise ValueError("compile=False: pass the policy itself instead of a CompiledPolicy.")
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self._compile_kwargs = kwargs
        self._compiled = None

    @property
    def spec(self):
        """The policy's output ``spec`` (TorchRL collectors read it to find the output keys)."""
        return getattr(self.policy, "spec", None)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.policy(tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._compiled is None:
            self._compiled = torch.compile(self._call, **self._compile_kwargs)
        out = self._compiled(uniform_tensordict(tensordict, self.in_keys))
        return tensordict.update(out.select(*self.out_keys, strict=False))

    def __getstate__(self) -> dict[str, Any]:
        # torch.compile's wrapper does not pickle; a worker compiles its own on its first call
        state = dict(super().__getstate__())
        state["_compiled"] = None
        return state
