"""Parameter updaters for ``recipes/continual_soc.py``: plain Adam steps or Meta-Experience Replay.

Both expose ``update(batch) -> dict of scalars`` and ``state_dict`` / ``load_state_dict`` so the
loop and its checkpoints treat them alike; target networks are moved by ``SoftUpdate`` outside.
"""

from __future__ import annotations

from typing import Any

import torch
from continual_soc_utils import uses_mer
from omegaconf import DictConfig
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_options.objectives import MetaExperienceReplay


class PlainUpdater:
    """One Adam step on the summed ``loss_*`` entries (the non-MER algos)."""

    def __init__(self, loss: LossModule, lr: float, max_grad_norm: float) -> None:
        self.loss = loss
        self.params = [p for p in loss.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=lr)
        self.max_grad_norm = max_grad_norm

    def update(self, batch) -> dict[str, torch.Tensor]:
        out = self.loss(batch)
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.max_grad_norm)
        self.optimizer.step()
        logs = {key: value.detach() for key, value in out.items() if value.numel() == 1}
        logs["grad_norm"] = grad_norm.detach()
        return logs

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])


class MERUpdater:
    """Meta-Experience Replay updates: the current batch plus reservoir memories."""

    def __init__(self, loss: LossModule, buffer: TensorDictReplayBuffer, cfg: DictConfig) -> None:
        mer_cfg = cfg.mer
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
        )
        self.optimizer = None
        if mer_cfg.meta_optimizer == "adam":
            self.optimizer = torch.optim.Adam(self.mer.params, lr=float(cfg.optim.lr))
            self.mer.meta_optimizer = self.optimizer

    def update(self, batch) -> dict[str, torch.Tensor]:
        out = self.mer.update(batch)
        return {key: value.detach() for key, value in out.items() if value.numel() == 1}

    def state_dict(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict() if self.optimizer is not None else {},
            "generator": self.mer.generator.get_state(),  # where the current batch goes
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.optimizer is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        self.mer.generator.set_state(state["generator"])


def make_updater(cfg: DictConfig, loss: LossModule, buffer: TensorDictReplayBuffer):
    if uses_mer(cfg.algo):
        return MERUpdater(loss, buffer, cfg)
    return PlainUpdater(loss, float(cfg.optim.lr), float(cfg.optim.max_grad_norm))


def make_target_updater(cfg: DictConfig, loss: LossModule) -> SoftUpdate:
    return SoftUpdate(loss, tau=float(cfg.loss.tau))
