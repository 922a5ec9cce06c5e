"""Meta-Experience Replay (Riemer et al. 2019) around any TorchRL ``LossModule``.

Reptile-style meta-updates over reservoir replay (DESIGN.md §4, paper eqs. 6-8 and 18), and
the first-order gradient-alignment objective of eq. 18 as an alternative meta objective.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer

from torchrl_options._compile import uniform_tensordict
from torchrl_options._specs import check_positive_int
from torchrl_options.objectives._mer_utils import (
    MetaOptimizerFactory,
    UpdateLog,
    build_meta_optimizer,
    check_arguments,
    flatten,
    global_norm,
)
from torchrl_options.objectives.update_step import compile_loss_function

logger = logging.getLogger(__name__)

__all__ = ["MetaExperienceReplay"]


class _Steppable(Protocol):
    def step(self) -> None: ...


class MetaExperienceReplay:
    """Meta-Experience Replay updater for a TorchRL loss and a reservoir replay buffer.

    Implements Algorithm 1 of Riemer et al. (2019), adapted to minibatches of transitions
    (DESIGN.md §4). For each incoming (current) batch, with θ₀ the parameters on entry:

    1. ``num_inner_batches`` (s) times: build an inner batch of ``inner_batch_steps`` (k)
       minibatches — the current batch (**always**, once) plus k−1 minibatches sampled from
       the replay buffer — and take one plain SGD step with lr ``inner_lr`` (α) on each, in
       sequence. Then the within-batch Reptile step θ ← θᵢ,₀ + β (θ − θᵢ,₀), with θᵢ,₀ the
       parameters at the start of inner batch i and β = ``within_batch_meta_lr``.
    2. The across-batch Reptile step θ ← θ₀ + γ (θ − θ₀), γ = ``across_batch_meta_lr``.
    3. If ``extend_buffer``, the current batch is offered to the buffer (after the update, as
       in Algorithm 1, so it is never drawn as its own memory).

    :meth:`update_from` owns the ordering of a training loop that collects a batch and then
    runs several updates on it: each update's current batch drawn from the newest data, the
    reservoir left alone during the updates and extended once with the collected data after
    the last one.

    To first order these updates minimise eq. 18, E[L_i + L_j − α ∂L_i/∂θ · ∂L_j/∂θ]: they
    reward gradient alignment (transfer, eq. 6) and punish conflict (interference, eq. 7).
    With ``meta_objective="gradient_alignment"`` eq. 18 is optimised directly instead: each
    inner batch is one SGD step on ``L_cur + mean_j L_j − alignment_coef · mean_j
    ∇L_cur·∇L_j`` computed by double backward (``create_graph=True``); β and γ still apply
    (keep them at 1 for plain eq. 18).

    The inner steps are plain SGD on purpose: the authors' code used Adam there, which breaks
    the Reptile interpretation (DESIGN.md §4). An outer optimiser can be combined through
    ``meta_optimizer``: the MER displacement is then turned into a pseudo-gradient
    ``(θ₀ − θ_MER) / inner_lr`` (so ``SGD(lr=inner_lr)`` reproduces pure MER), θ is reset to
    θ₀ and ``meta_optimizer.step()`` is called — Reptile with an Adam outer loop, as in
    Nichol et al. (2018). Pass a factory, ``meta_optimizer=lambda params:
    torch.optim.Adam(params, lr=3e-4)``, to build it over MER's own parameters
    (:attr:`params`); it is checked at construction.

    The loss must return a TensorDict; its ``loss_*`` entries are summed. Parameters are
    ``loss_module.parameters()`` that require grad: these cover the ``TensorDictParams`` of
    TorchRL losses (e.g. the vmapped critics of ``SACLoss``, ``actor_network_params``,
    ``log_alpha``) and are the same tensors the actor used for collection holds. Target
    parameters are buffers in TorchRL (``target_*_params``), so they are never touched: move
    them with :class:`~torchrl.objectives.SoftUpdate` after :meth:`update`. Parameters whose
    name has a ``target_`` component are excluded defensively.

    While the buffer holds fewer than ``min_memory_size`` items (start of training) only
    the current batch is used (k is effectively 1 and ``grad_cosine`` is NaN).

    Args:
        loss_module (nn.Module): a LossModule (or any module mapping a TensorDict to a
            TensorDict with ``loss_*`` entries).
        replay_buffer (ReplayBuffer): the memory, typically a ``TensorDictReplayBuffer`` with
            a :class:`~torchrl_options.data.ReservoirWriter`.

    Keyword Args:
        inner_lr (float): α, the lr of the inner SGD steps. Must be > 0.
        within_batch_meta_lr (float): β in (0, 1]. Defaults to 1.
        across_batch_meta_lr (float): γ in (0, 1]. Defaults to 1.
        num_inner_batches (int): s >= 1. Defaults to 1.
        inner_batch_steps (int): k >= 1, minibatches per inner batch, the current one
            included. Defaults to 2 (current + one memory batch).
        memory_batch_size (int, optional): size of each memory minibatch. Defaults to the
            current batch's size.
        min_memory_size (int, optional): buffer length below which no memory is used.
            Defaults to 1 (any non-empty buffer is sampled, with replacement).
        current_batch_position (str): where the current batch sits in each inner batch:
            ``"first"``, ``"last"`` or ``"random"`` (Riemer et al. shuffle). Defaults to
            ``"random"``.
        meta_objective (str): ``"reptile"`` (MER) or ``"gradient_alignment"`` (eq. 18).
        alignment_coef (float): α of eq. 18 (``gradient_alignment`` only). Defaults to 0.
        meta_optimizer (torch.optim.Optimizer or callable, optional): outer optimiser over
            exactly MER's parameters (:attr:`params`: all of them, no other trainable tensor),
            or a factory ``params -> Optimizer`` called once with that list. ``None``
            (default) is pure MER. Also settable after construction
            (``mer.meta_optimizer = ...``), with the same check.
        max_grad_norm (float, optional): clip each inner gradient to this global norm.
        exact_grad_cosine (bool): in ``reptile`` mode, spend one extra backward per inner
            batch so ``grad_cosine`` compares current and memory gradients at the same θ;
            by default it reuses the inner-step gradients (taken O(α) apart). Defaults to
            ``False``.
        extend_buffer (bool): offer the current batch to the buffer after the update.
            Defaults to ``True``.
        parameters (iterable of tensors, optional): override the parameters to update.
        generator (torch.Generator, optional): RNG for ``current_batch_position="random"``.
        compile (bool or dict): compile the loss forward and backward of every inner step with
            ``torch.compile`` (``True``: its defaults; a dict: its kwargs). Defaults to ``False``.
        compile_mode (str, optional): ``torch.compile``'s ``mode``.

    Raises:
        ValueError: naming a bad argument and its accepted values, or a ``meta_optimizer``
            that does not optimise exactly :attr:`params`.
        TypeError: ``meta_optimizer`` is neither an optimizer nor a factory of one.

    :meth:`update` returns a TensorDict with: every scalar entry of the loss averaged over
    all inner steps (``loss_*``, ``alpha``...), ``current_loss`` / ``memory_loss`` (summed loss
    on current / memory minibatches; not named ``loss_*`` so that summing ``loss_*`` entries
    of the result does not count them twice), ``grad_cosine`` and ``grad_dot`` (current vs memory
    gradient, averaged over inner batches; > 0 transfer, < 0 interference), ``alignment_dot``
    (the differentiated eq. 18 term, NaN in ``reptile`` mode), ``num_memory_batches``,
    ``num_inner_steps`` and ``meta_step_norm`` = ‖θ_new − θ₀‖.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
        >>> from torchrl_options.data import ReservoirWriter
        >>> from torchrl_options.objectives import MetaExperienceReplay
        >>> class MSELoss(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = TensorDictModule(torch.nn.Linear(3, 1), ["x"], ["pred"])
        ...     def forward(self, td):
        ...         td = self.net(td.copy())
        ...         return TensorDict({"loss_mse": (td["pred"] - td["y"]).pow(2).mean()})
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(1000), writer=ReservoirWriter(seed=0),
        ...     sampler=RandomSampler())
        >>> mer = MetaExperienceReplay(MSELoss(), rb, inner_lr=0.03,
        ...     within_batch_meta_lr=0.5, across_batch_meta_lr=1.0,
        ...     num_inner_batches=2, inner_batch_steps=3)
        >>> for _ in range(3):
        ...     batch = TensorDict({"x": torch.randn(16, 3), "y": torch.randn(16, 1)}, [16])
        ...     out = mer.update(batch)
        >>> len(rb), int(out["num_memory_batches"]), int(out["num_inner_steps"])
        (48, 4, 6)
        >>> bool(-1 <= out["grad_cosine"] <= 1)
        True
    """

    def __init__(
        self,
        loss_module: nn.Module,
        replay_buffer: ReplayBuffer,
        *,
        inner_lr: float,
        within_batch_meta_lr: float = 1.0,
        across_batch_meta_lr: float = 1.0,
        num_inner_batches: int = 1,
        inner_batch_steps: int = 2,
        memory_batch_size: int | None = None,
        min_memory_size: int = 1,
        current_batch_position: str = "random",
        meta_objective: str = "reptile",
        alignment_coef: float = 0.0,
        meta_optimizer: torch.optim.Optimizer | MetaOptimizerFactory | None = None,
        max_grad_norm: float | None = None,
        exact_grad_cosine: bool = False,
        extend_buffer: bool = True,
        parameters: Iterable[torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
        compile: bool | dict[str, Any] = False,
        compile_mode: str | None = None,
    ) -> None:
        check_arguments(
            inner_lr=inner_lr,
            within_batch_meta_lr=within_batch_meta_lr,
            across_batch_meta_lr=across_batch_meta_lr,
            num_inner_batches=num_inner_batches,
            inner_batch_steps=inner_batch_steps,
            min_memory_size=min_memory_size,
            memory_batch_size=memory_batch_size,
            current_batch_position=current_batch_position,
            meta_objective=meta_objective,
            alignment_coef=alignment_coef,
            max_grad_norm=max_grad_norm,
        )
        self.loss_module = loss_module
        # The loss forward (and, through AOTAutograd, its backward) is what costs: compile it;
        # the SGD and Reptile steps are foreach ops already.
        self._loss_call = compile_loss_function(loss_module, loss_module, compile, compile_mode)
        in_keys = getattr(loss_module, "in_keys", None)
        self._loss_in_keys = list(in_keys) if isinstance(in_keys, (list, tuple)) else None
        self.replay_buffer = replay_buffer
        self.inner_lr = float(inner_lr)
        self.within_batch_meta_lr = float(within_batch_meta_lr)
        self.across_batch_meta_lr = float(across_batch_meta_lr)
        self.num_inner_batches = num_inner_batches
        self.inner_batch_steps = inner_batch_steps
        self.memory_batch_size = memory_batch_size
        self.min_memory_size = min_memory_size
        self.current_batch_position = current_batch_position
        self.meta_objective = meta_objective
        self.alignment_coef = float(alignment_coef)
        self.max_grad_norm = max_grad_norm
        self.exact_grad_cosine = exact_grad_cosine
        self.extend_buffer = extend_buffer
        self.generator = generator
        self.params = self._collect_parameters(loss_module, parameters)
        self.meta_optimizer = meta_optimizer  # checked against self.params (the setter)

    @property
    def meta_optimizer(self) -> torch.optim.Optimizer | None:
        """The outer optimiser (``None``: pure MER); setting it checks it as the constructor does."""
        return self._meta_optimizer

    @meta_optimizer.setter
    def meta_optimizer(self, value) -> None:
        self._meta_optimizer = build_meta_optimizer(value, self.params)

    @staticmethod
    def _collect_parameters(
        loss_module: nn.Module, parameters: Iterable[torch.Tensor] | None
    ) -> list[torch.Tensor]:
        if parameters is not None:
            params = [p for p in parameters if p.requires_grad]
        else:
            params = []
            for name, param in loss_module.named_parameters():
                if any(part.startswith("target_") for part in name.split(".")):
                    logger.warning("MER skips target parameter %s (SoftUpdate owns it).", name)
                    continue
                if param.requires_grad:
                    params.append(param)
        if not params:
            raise ValueError("MetaExperienceReplay found no trainable parameters.")
        # Two parameters over the same memory would be moved twice by every SGD/Reptile
        # step (disjoint views of one storage, e.g. consolidated params, are fine).
        spans = []
        for index, param in enumerate(params):
            extent = 1 + sum(
                (size - 1) * stride for size, stride in zip(param.shape, param.stride())
            )
            start = param.data_ptr()
            spans.append((start, start + extent * param.element_size(), index))
        spans.sort()
        for (_, end, first), (start, _, second) in zip(spans, spans[1:]):
            if start < end:
                raise ValueError(
                    f"parameters {first} and {second} share memory; pass `parameters=` with "
                    "each tensor once."
                )
        return params

    # ------------------------------------------------------------------ losses and grads
    def _loss(self, batch: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        # A shallow copy: losses may write keys into their input, and the current batch
        # is reused for every inner batch and finally stored in the buffer.
        if self._loss_call is not self.loss_module:
            batch = uniform_tensordict(batch, self._loss_in_keys)
        else:
            batch = batch.copy()
        out = self._loss_call(batch)
        if not isinstance(out, TensorDictBase):
            raise TypeError(f"The loss module must return a TensorDict, got {type(out).__name__}.")
        loss_keys = [key for key in out.keys() if isinstance(key, str) and key.startswith("loss_")]
        if not loss_keys:
            raise KeyError(f"The loss module returned no 'loss_*' entry: {list(out.keys())}.")
        total = sum(out.get(key) for key in loss_keys)
        return total, out

    def _grads(
        self, total: torch.Tensor, create_graph: bool = False, retain_graph: bool = False
    ) -> list[torch.Tensor]:
        grads = torch.autograd.grad(
            total,
            self.params,
            allow_unused=True,
            create_graph=create_graph,
            retain_graph=retain_graph or create_graph,
        )
        return [torch.zeros_like(p) if g is None else g for p, g in zip(self.params, grads)]

    @torch.no_grad()
    def _sgd_step(self, grads: list[torch.Tensor], log: UpdateLog) -> None:
        """One SGD step on ``grads``, clipped to ``max_grad_norm``; one norm serves both the
        clipping and the check that a non-finite gradient is never applied (one NaN would
        reach every parameter)."""
        norm = global_norm(grads)
        if not torch.isfinite(norm):
            log.skipped_steps += 1
            return
        if self.max_grad_norm is not None:
            scale = (self.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)
            grads = torch._foreach_mul(grads, scale)
        torch._foreach_add_(self.params, grads, alpha=-self.inner_lr)

    @torch.no_grad()
    def _interpolate(self, start: list[torch.Tensor], weight: float) -> None:
        """θ ← start + weight · (θ − start); a no-op (bit-exact) for weight = 1."""
        if weight == 1.0:
            return
        # start + w (θ - start) = θ + (1 - w) (start - θ)
        torch._foreach_lerp_(self.params, start, 1.0 - weight)

    def _snapshot(self) -> list[torch.Tensor]:
        return [p.detach().clone() for p in self.params]

    # ------------------------------------------------------------------ batches
    def _memory_batches(self, batch_size: int) -> list[TensorDictBase]:
        if len(self.replay_buffer) < self.min_memory_size:
            return []
        size = self.memory_batch_size or batch_size
        return [self.replay_buffer.sample(size) for _ in range(self.inner_batch_steps - 1)]

    def _current_index(self, num_memory: int) -> int:
        if self.current_batch_position == "first" or num_memory == 0:
            return 0
        if self.current_batch_position == "last":
            return num_memory
        return int(torch.randint(num_memory + 1, (), generator=self.generator))

    # ------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """Runs the MER meta-update for one incoming batch (see the class docstring).

        Args:
            batch (TensorDictBase): the current batch, flat (``batch.ndim == 1``).

        Returns:
            a TensorDict of detached scalar losses and diagnostics.
        """
        out = self._meta_update(batch)
        if self.extend_buffer:
            self.replay_buffer.extend(batch)
        return out

    def update_from(
        self,
        collected: TensorDictBase,
        num_updates: int,
        batch_size: int,
        target_updater: _Steppable | None = None,
    ) -> Iterator[TensorDictBase]:
        """``num_updates`` meta-updates on newly collected data, then the reservoir update.

        The ordering of Riemer et al. (2019), *Learning to Learn without Forgetting by
        Maximizing Transfer and Minimizing Interference*, Algorithm 1, for a loop that
        collects a batch of transitions and then updates on it several times: for each update

        1. the current batch is ``batch_size`` rows of ``collected`` drawn with replacement,
           ``collected[torch.randint(len(collected), (batch_size,), device=collected.device)]``
           (the global RNG, so a seeded run draws the same rows as that one line would);
        2. :meth:`update` runs on it *without* extending the buffer (whatever
           ``extend_buffer`` says): memories come from the reservoir as it was before this
           collection, so no transition is replayed as a memory of itself;
        3. ``target_updater.step()`` moves the target networks (e.g. ``SoftUpdate``), whether
           or not the update was applied.

        After the last update the reservoir is extended once with all of ``collected``.
        ``num_updates=0`` only extends it (e.g. before learning starts).

        Args:
            collected (TensorDictBase): the newest transitions, flat (``ndim == 1``).
            num_updates (int): updates to run, >= 0.
            batch_size (int): rows of each current batch, >= 1.
            target_updater (optional): anything with a ``step()`` method, called after each
                update. Defaults to ``None``.

        Returns:
            an iterator yielding the TensorDict of :meth:`update` after each update; the
            reservoir is extended when it is exhausted. Consume it whole (a ``for`` loop, or
            ``list(...)``); stopping early (``break``, an exception) leaves the reservoir
            as it was.

        Raises:
            ValueError: ``collected`` is not flat or is empty while ``num_updates > 0``, or
                ``num_updates`` / ``batch_size`` is not a valid int.
            TypeError: ``target_updater`` has no ``step()`` method.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from tensordict.nn import TensorDictModule
            >>> from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
            >>> from torchrl_options.data import ReservoirWriter
            >>> from torchrl_options.objectives import MetaExperienceReplay
            >>> class MSELoss(torch.nn.Module):
            ...     def __init__(self):
            ...         super().__init__()
            ...         self.net = TensorDictModule(torch.nn.Linear(3, 1), ["x"], ["pred"])
            ...     def forward(self, td):
            ...         td = self.net(td.copy())
            ...         return TensorDict({"loss_mse": (td["pred"] - td["y"]).pow(2).mean()})
            >>> rb = TensorDictReplayBuffer(
            ...     storage=LazyTensorStorage(1000), writer=ReservoirWriter(seed=0),
            ...     sampler=RandomSampler())
            >>> mer = MetaExperienceReplay(MSELoss(), rb, inner_lr=0.03,
            ...     meta_optimizer=lambda params: torch.optim.Adam(params, lr=1e-3))
            >>> _ = torch.manual_seed(0)
            >>> for _ in range(2):  # two collections of 40 transitions, 3 updates each
            ...     collected = TensorDict({"x": torch.randn(40, 3), "y": torch.randn(40, 1)}, [40])
            ...     for out in mer.update_from(collected, num_updates=3, batch_size=16):
            ...         assert len(rb) in (0, 40)  # never extended during the updates
            >>> len(rb), int(out["num_memory_batches"])
            (80, 1)
        """
        if collected.ndim != 1:
            raise ValueError(
                "update_from expects flat collected data (ndim=1), got batch_size="
                f"{collected.batch_size}; use collected.reshape(-1)."
            )
        if not isinstance(num_updates, int) or isinstance(num_updates, bool) or num_updates < 0:
            raise ValueError(f"num_updates must be an int >= 0, got {num_updates!r}.")
        check_positive_int("batch_size", batch_size)
        if num_updates and not collected.shape[0]:
            raise ValueError("update_from got no collected data to draw current batches from.")
        if target_updater is not None and not callable(getattr(target_updater, "step", None)):
            raise TypeError(
                "target_updater must be None or have a step() method (e.g. torchrl's "
                f"SoftUpdate), got {type(target_updater).__name__}."
            )
        return self._update_from(collected, num_updates, batch_size, target_updater)

    def _update_from(
        self,
        collected: TensorDictBase,
        num_updates: int,
        batch_size: int,
        target_updater: _Steppable | None,
    ) -> Iterator[TensorDictBase]:
        for _ in range(num_updates):
            index = torch.randint(collected.shape[0], (batch_size,), device=collected.device)
            out = self._meta_update(collected[index])
            if target_updater is not None:
                target_updater.step()
            yield out
        if collected.shape[0]:
            self.replay_buffer.extend(collected)  # after the updates (Algorithm 1)

    @torch.enable_grad()
    def _meta_update(self, batch: TensorDictBase) -> TensorDictBase:
        """:meth:`update` without the buffer extension."""
        if batch.ndim != 1:
            raise ValueError(
                f"MER expects a flat current batch (ndim=1), got batch_size={batch.batch_size}; "
                "use batch.reshape(-1)."
            )
        start = self._snapshot()
        log = UpdateLog()
        for _ in range(self.num_inner_batches):
            inner_start = self._snapshot() if self.within_batch_meta_lr != 1.0 else None
            memory = self._memory_batches(batch.shape[0])
            log.num_memory_batches += len(memory)
            if self.meta_objective == "reptile":
                self._reptile_inner_batch(batch, memory, log)
            else:
                self._alignment_inner_batch(batch, memory, log)
            if inner_start is not None:
                self._interpolate(inner_start, self.within_batch_meta_lr)
        self._interpolate(start, self.across_batch_meta_lr)
        with torch.no_grad():
            step_norm = global_norm(torch._foreach_sub(self.params, start))
            if not torch.isfinite(step_norm):  # never keep non-finite parameters
                torch._foreach_copy_(self.params, start)
                log.update_skipped = True
        if log.skipped_steps == log.num_steps:
            log.update_skipped = True  # nothing was applied
        if self.meta_optimizer is not None and not log.update_skipped:
            self._outer_step(start)
        return log.result(step_norm)

    def _reptile_inner_batch(
        self, batch: TensorDictBase, memory: list[TensorDictBase], log: UpdateLog
    ) -> None:
        position = self._current_index(len(memory))
        sequence = list(memory)
        sequence.insert(position, batch)
        current_grads = memory_grads = None
        for index, minibatch in enumerate(sequence):
            is_current = index == position
            total, out = self._loss(minibatch)
            grads = self._grads(total)
            log.add(out, total, is_current)
            if is_current:
                current_grads = grads
                if self.exact_grad_cosine and memory:
                    # one extra backward: a memory gradient at the current batch's θ
                    memory_grads = self._grads(self._loss(memory[0])[0])
            elif memory_grads is None:
                memory_grads = grads  # the first memory batch of the sequence
            self._sgd_step(grads, log)
        if memory:
            with torch.no_grad():
                log.add_alignment(flatten(current_grads), flatten(memory_grads))

    def _alignment_inner_batch(
        self, batch: TensorDictBase, memory: list[TensorDictBase], log: UpdateLog
    ) -> None:
        current_total, current_out = self._loss(batch)
        log.add(current_out, current_total, True)
        if not memory:
            self._sgd_step(self._grads(current_total), log)
            return
        # Double backward only when the dot product is differentiated (alignment_coef > 0).
        differentiate = self.alignment_coef > 0
        current_grads = self._grads(current_total, differentiate, retain_graph=True)
        current_flat = flatten(current_grads)  # once for every memory batch
        objective = current_total
        dots = []
        for minibatch in memory:
            total, out = self._loss(minibatch)
            log.add(out, total, False)
            grads = flatten(self._grads(total, differentiate, retain_graph=True))
            dot = torch.dot(current_flat, grads)
            dots.append(dot.detach())
            objective = objective + (total - self.alignment_coef * dot) / len(memory)
            with torch.no_grad():
                log.add_alignment(current_flat, grads)
        log.alignment_dots.append(torch.stack(dots).mean())
        self._sgd_step(self._grads(objective), log)

    @torch.no_grad()
    def _outer_step(self, start: list[torch.Tensor]) -> None:
        # Reptile with an outer optimiser: the displacement is a pseudo-gradient, scaled
        # by 1/inner_lr so that SGD(lr=inner_lr) reproduces pure MER.
        displacement = torch._foreach_sub(start, self.params)
        torch._foreach_div_(displacement, self.inner_lr)
        for param, grad in zip(self.params, displacement):
            param.grad = grad  # an attribute per tensor: no foreach form
        torch._foreach_copy_(self.params, start)
        self.meta_optimizer.step()
        self.meta_optimizer.zero_grad(set_to_none=True)
