"""One optimisation step of a TorchRL loss, optionally compiled as one function.

The step of TorchRL's sota recipes (``sota-implementations/sac/sac.py``: ``update``): loss
forward, backward of the summed ``loss_*`` entries, optional gradient clipping, optimizer step,
``zero_grad`` and the target update, traced by ``torch.compile`` as a whole when asked, and
captured in CUDA graphs by tensordict's ``CudaGraphModule`` on a GPU.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import TargetNetUpdater

from torchrl_options._compile import compile_kwargs, with_inductor_options
from torchrl_options.objectives._compile_passes import ReluBackwardAsSign
from torchrl_options.objectives._mer_utils import global_norm

logger = logging.getLogger(__name__)

__all__ = ["UpdateStep", "compile_kwargs"]


def compile_loss_function(
    fn: Callable, loss_module: nn.Module, compile: bool | dict[str, Any], mode: str | None = None
) -> Callable:
    """``fn`` compiled as ``compile`` / ``mode`` ask (see :func:`compile_kwargs`), or ``fn``.

    ``fn`` runs ``loss_module`` (the loss itself, or a step that calls it). Before compiling,
    what a TorchRL ``LossModule`` creates on its first call is built:
    ``LossModule.value_estimator`` is made on first access and registered as a submodule:
    built inside a compiled function, it changes ``len(loss._modules)``, a guard of the first
    graph, and the whole step compiles a second time (about a third of the warm-up on a CPU).
    A loss without a default estimator (``default_value_estimator = None``, e.g. a custom
    ``LossModule`` that never bootstraps) is left alone: building one would raise. Inductor
    gets :func:`with_training_passes` and, on a CPU, a C++ wrapper
    (:func:`~torchrl_options.objectives.default_inductor_options`).
    """
    kwargs = compile_kwargs(compile, mode, module=loss_module)
    if kwargs is None:
        return fn
    lazy = getattr(loss_module, "_value_estimator", True) is None
    if lazy and getattr(loss_module, "default_value_estimator", None) is not None:
        loss_module.value_estimator  # noqa: B018 - the property builds the default estimator
    return torch.compile(fn, **with_training_passes(kwargs))


def with_training_passes(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``torch.compile`` kwargs with :class:`ReluBackwardAsSign` as inductor's joint-graph pass.

    Only for the inductor backend (the default) and only where the caller set no
    ``joint_custom_pre_pass`` of their own (``options={"joint_custom_pre_pass": None}`` turns
    the pass off). ``torch.compile`` takes ``mode`` or ``options``, not both: a ``mode`` is
    replaced by the inductor options it stands for (``torch._inductor.list_mode_options``).

    Examples:
        >>> sorted(with_training_passes({})["options"])
        ['joint_custom_pre_pass']
        >>> with_training_passes({"backend": "aot_eager"})
        {'backend': 'aot_eager'}
    """
    return with_inductor_options(kwargs, joint_custom_pre_pass=ReluBackwardAsSign())


class UpdateStep:
    """``step(batch) -> TensorDict``: one gradient step of ``loss_module`` on ``batch``.

    Runs ``loss_module(batch)``, back-propagates the sum of its ``loss_*`` entries, clips the
    gradient norm of the optimizer's parameters (``max_grad_norm``), steps the optimizer,
    zeroes the gradients and moves the targets (``target_updater.step()``). Returns the loss's
    scalar outputs, detached, plus ``grad_norm`` (the norm before clipping) and
    ``update_skipped``: an update whose loss or gradient norm is not finite is never applied
    (neither the optimizer nor the targets move); ``num_skipped`` and ``consecutive_skipped``
    count such updates.

    With ``compile`` the whole step is one ``torch.compile``'d function, as in TorchRL's sota
    recipes: dynamo traces the loss, the optimizer's foreach update and the polyak update,
    AOTAutograd compiles the backward. Build the optimizer with ``foreach=True`` (default on
    CPU and CUDA) or ``fused=True``; on a GPU ``capturable=True`` is needed for
    ``cudagraphs``. The first calls compile (about a minute per graph on a CPU; the inductor
    FX-graph cache, on by default, makes a second process with the same shapes pay much
    less).

    Args:
        loss_module: a TorchRL ``LossModule`` (any module returning ``loss_*`` entries).
        optimizer: over the loss's parameters.
        target_updater: e.g. :class:`torchrl.objectives.SoftUpdate`; ``None`` skips it.

    Keyword Args:
        max_grad_norm (float, optional): clip the global gradient norm. Defaults to ``None``.
        compile (bool or dict): ``True`` or ``torch.compile`` kwargs to compile the step.
            Defaults to ``False``.
        compile_mode (str, optional): ``torch.compile``'s ``mode``.
        cudagraphs (bool): wrap the step in ``tensordict.nn.CudaGraphModule`` (CUDA only).
        cudagraph_warmup (int): eager calls before the graph is captured. Defaults to 5.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> class MSELoss(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = TensorDictModule(torch.nn.Linear(3, 1), ["x"], ["pred"])
        ...     def forward(self, td):
        ...         td = self.net(td.copy())
        ...         return TensorDict({"loss_mse": (td["pred"] - td["y"]).pow(2).mean()})
        >>> loss = MSELoss()
        >>> step = UpdateStep(loss, torch.optim.SGD(loss.parameters(), lr=0.1), max_grad_norm=1.0)
        >>> td = TensorDict({"x": torch.randn(8, 3), "y": torch.randn(8, 1)}, [8])
        >>> first = step(td)["loss_mse"]
        >>> bool(step(td)["loss_mse"] < first)
        True
    """

    def __init__(
        self,
        loss_module: nn.Module,
        optimizer: torch.optim.Optimizer,
        target_updater: TargetNetUpdater | None = None,
        *,
        max_grad_norm: float | None = None,
        compile: bool | dict[str, Any] = False,
        compile_mode: str | None = None,
        cudagraphs: bool = False,
        cudagraph_warmup: int = 5,
    ) -> None:
        if max_grad_norm is not None and not max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be None or > 0, got {max_grad_norm!r}.")
        self.loss_module = loss_module
        self.optimizer = optimizer
        self.target_updater = target_updater
        self.max_grad_norm = max_grad_norm
        self.params = [p for group in optimizer.param_groups for p in group["params"]]
        self.num_skipped = 0  # updates not applied: non-finite loss or gradient
        self.consecutive_skipped = 0
        self._step = compile_loss_function(self._eager_step, loss_module, compile, compile_mode)
        if cudagraphs:
            device = self.params[0].device if self.params else torch.device("cpu")
            if device.type != "cuda":
                raise ValueError(f"cudagraphs=True needs CUDA parameters, got device={device}.")
            from tensordict.nn import CudaGraphModule

            self._step = CudaGraphModule(
                self._step, in_keys=[], out_keys=[], warmup=cudagraph_warmup
            )

    def _eager_step(self, batch: TensorDictBase) -> TensorDictBase:
        out = self.loss_module(batch)
        total = sum(out.get(key) for key in out.keys() if str(key).startswith("loss_"))
        total.backward()
        if self.max_grad_norm is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(
                self.params, self.max_grad_norm, foreach=True
            )
        else:
            grads = [p.grad for p in self.params if p.grad is not None]
            grad_norm = global_norm(grads) if grads else torch.zeros((), device=total.device)
        finite = torch.isfinite(total) & torch.isfinite(grad_norm)
        if finite:  # a non-finite loss or gradient is never applied (nor are the targets moved)
            self.optimizer.step()
            if self.target_updater is not None:
                self.target_updater.step()
        self.optimizer.zero_grad(set_to_none=True)
        scalars = {key: value.detach() for key, value in out.items() if value.numel() == 1}
        scalars["grad_norm"] = grad_norm.detach()
        scalars["update_skipped"] = (~finite).float().detach()
        return TensorDict(scalars, batch_size=[])

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        out = self._step(batch)
        if bool(out["update_skipped"]):
            self.num_skipped += 1
            self.consecutive_skipped += 1
            if self.num_skipped == 1:
                logger.warning(
                    "UpdateStep skipped an update with a non-finite loss or gradient "
                    "(loss outputs: %s); skips are counted in `num_skipped`.",
                    {k: float(v) for k, v in out.items() if k.startswith("loss_")},
                )
        else:
            self.consecutive_skipped = 0
        return out
