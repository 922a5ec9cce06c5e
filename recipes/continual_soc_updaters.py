"""Parameter updaters for ``recipes/continual_soc.py``: plain Adam steps or Meta-Experience Replay.

Both expose ``update(batch) -> dict of scalars`` and ``state_dict`` / ``load_state_dict`` so the
loop and its checkpoints treat them alike; each moves the target networks (``SoftUpdate``) after
its update, inside the compiled step for the plain updater.
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from continual_soc_utils import uses_mer
from omegaconf import DictConfig
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_options.objectives import MetaExperienceReplay, UpdateStep


class PlainUpdater:
    """One Adam step on the summed ``loss_*`` entries and the polyak update (the non-MER algos),
    one compiled function with ``compile.compile=true`` (:class:`UpdateStep`)."""

    def __init__(self, loss: LossModule, target_updater: SoftUpdate, cfg: DictConfig) -> None:
        self.params = [p for p in loss.parameters() if p.requires_grad]
        compile_cfg = cfg.compile
        # capturable: the step count lives on the device, as CUDA graphs need
        self.optimizer = torch.optim.Adam(
            self.params, lr=float(cfg.optim.lr), capturable=bool(compile_cfg.cudagraphs)
        )
        self.step = UpdateStep(
            loss,
            self.optimizer,
            target_updater,
            max_grad_norm=float(cfg.optim.max_grad_norm),
            compile=bool(compile_cfg.compile),
            compile_mode=compile_cfg.compile_mode,
            cudagraphs=bool(compile_cfg.cudagraphs),
        )

    def update(self, batch) -> dict[str, torch.Tensor]:
        return dict(self.step(batch).items())

    def reset_optimizer(self) -> None:
        """Forget the optimizer state (Adam's moments and step counts), keep the parameters."""
        self.optimizer.state.clear()

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])


class MERUpdater:
    """Meta-Experience Replay updates: the current batch plus reservoir memories."""

    def __init__(
        self,
        loss: LossModule,
        buffer: TensorDictReplayBuffer,
        target_updater: SoftUpdate,
        cfg: DictConfig,
    ) -> None:
        mer_cfg = cfg.mer
        self.target_updater = target_updater
        meta_optimizer = None
        if mer_cfg.meta_optimizer == "adam":
            meta_optimizer = functools.partial(torch.optim.Adam, lr=float(cfg.optim.lr))
        self.mer = MetaExperienceReplay(
            loss,
            buffer,
            inner_lr=float(mer_cfg.inner_lr),
            within_batch_meta_lr=float(mer_cfg.within_batch_beta),
            across_batch_meta_lr=float(mer_cfg.across_batch_gamma),
            num_inner_batches=int(mer_cfg.num_batches),
            inner_batch_steps=int(mer_cfg.batches_per_step),
            memory_batch_size=int(cfg.optim.batch_size),
            max_grad_norm=float(cfg.optim.max_grad_norm),
            extend_buffer=False,  # the loop writes each collected batch once, after its updates
            generator=torch.Generator().manual_seed(int(cfg.seed)),
            compile=bool(cfg.compile.compile),
            compile_mode=cfg.compile.compile_mode,
            meta_optimizer=meta_optimizer,  # built over MER's own parameters, checked there
        )
        self.optimizer = self.mer.meta_optimizer

    def update(self, batch) -> dict[str, torch.Tensor]:
        out = self.mer.update(batch)
        self.target_updater.step()
        return {key: value.detach() for key, value in out.items() if value.numel() == 1}

    def reset_optimizer(self) -> None:
        """Forget the meta-optimizer's state (the inner steps are plain SGD: they have none)."""
        if self.optimizer is not None:
            self.optimizer.state.clear()

    def state_dict(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else {},
            "generator": self.mer.generator.get_state(),  # where the current batch goes
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.optimizer is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        self.mer.generator.set_state(state["generator"])


def make_updater(
    cfg: DictConfig, loss: LossModule, buffer: TensorDictReplayBuffer, target_updater: SoftUpdate
):
    """MER or plain updates; either moves the targets after each update."""
    if uses_mer(cfg.algo):
        return MERUpdater(loss, buffer, target_updater, cfg)
    return PlainUpdater(loss, target_updater, cfg)


def make_target_updater(cfg: DictConfig, loss: LossModule) -> SoftUpdate:
    return SoftUpdate(loss, tau=float(cfg.loss.tau))
