"""Tiny linear networks and batches for the SoftOptionCriticLoss tests (no test in here).

Every head is a plain ``TensorDictModule`` over ``nn.Linear`` so that each target can be
recomputed by hand from the weights: ``Q_phi(s, ., a) = W [s; a] + b``, ``Q_psi(s, .) = W s + b``,
``beta(s) = sigmoid(W s + b)``, ``pi_w = TanhNormal(loc_w(s), exp(log_scale_w(s)))``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_options.objectives import SoftOptionCriticLoss

N_OBS, N_ACT, N_OPT = 2, 1, 2


class OptionGaussianHead(nn.Module):
    """``(obs, option) -> (loc, scale)`` of the given option, linear in ``obs``."""

    def __init__(self, n_obs: int, n_act: int, n_opt: int, hidden: int = 0) -> None:
        super().__init__()
        self.n_act, self.n_opt = n_act, n_opt
        self.trunk = nn.Sequential(nn.Linear(n_obs, hidden), nn.Tanh()) if hidden else nn.Identity()
        width = hidden or n_obs
        self.loc = nn.Linear(width, n_opt * n_act)
        self.log_scale = nn.Linear(width, n_opt * n_act)

    def forward(self, obs: torch.Tensor, option: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        index = option[..., None, None].expand(*option.shape, 1, self.n_act)
        loc = self.loc(h).unflatten(-1, (self.n_opt, self.n_act)).gather(-2, index).squeeze(-2)
        log_scale = (
            self.log_scale(h).unflatten(-1, (self.n_opt, self.n_act)).gather(-2, index).squeeze(-2)
        )
        return loc, log_scale.clamp(-5, 2).exp()


class CatLinear(nn.Module):
    """``(obs, act) -> [*B, n]``, a linear (or small MLP) intra-option critic."""

    def __init__(self, n_in: int, n_out: int, hidden: int = 0) -> None:
        super().__init__()
        if hidden:
            self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, n_out))
        else:
            self.net = nn.Linear(n_in, n_out)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], -1))


def mlp_or_linear(
    n_in: int, n_out: int, hidden: int, out_activation: nn.Module | None = None
) -> nn.Module:
    layers = (
        [nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, n_out)]
        if hidden
        else [nn.Linear(n_in, n_out)]
    )
    if out_activation is not None:
        layers.append(out_activation)
    return nn.Sequential(*layers)


def make_nets(n_obs: int = N_OBS, n_act: int = N_ACT, n_opt: int = N_OPT, hidden: int = 0):
    actor = ProbabilisticActor(
        TensorDictModule(
            OptionGaussianHead(n_obs, n_act, n_opt, hidden),
            ["observation", "option"],
            ["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
        spec=Bounded(-1.0, 1.0, (n_act,)),
    )
    intra = TensorDictModule(
        CatLinear(n_obs + n_act, n_opt, hidden), ["observation", "action"], ["intra_option_value"]
    )
    inter = TensorDictModule(mlp_or_linear(n_obs, n_opt, hidden), ["observation"], ["option_value"])
    termination = TensorDictModule(
        mlp_or_linear(n_obs, n_opt, hidden, nn.Sigmoid()), ["observation"], ["termination_prob"]
    )
    return actor, intra, inter, termination


def make_loss(n_opt: int = N_OPT, hidden: int = 0, **kwargs) -> SoftOptionCriticLoss:
    actor, intra, inter, termination = make_nets(n_opt=n_opt, hidden=hidden)
    kwargs.setdefault("fixed_alpha", True)
    kwargs.setdefault("alpha_init", 0.2)
    return SoftOptionCriticLoss(actor, intra, inter, termination, num_options=n_opt, **kwargs)


def make_batch(
    batch: int = 3, n_obs: int = N_OBS, n_act: int = N_ACT, n_opt: int = N_OPT, seed: int = 1
) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(batch, n_obs, generator=g),
            "option": torch.arange(batch) % n_opt,
            "action": torch.rand(batch, n_act, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, n_obs, generator=g),
                "reward": torch.randn(batch, 1, generator=g),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


def set_linear_members(params: TensorDict, prefix: tuple, weights: list, biases: list) -> None:
    """Writes ``weights[i]``/``biases[i]`` into ensemble member ``i`` of a linear layer."""
    with torch.no_grad():
        for i, (w, b) in enumerate(zip(weights, biases)):
            params.get((*prefix, "weight")).data[i].copy_(torch.as_tensor(w, dtype=torch.float32))
            params.get((*prefix, "bias")).data[i].copy_(torch.as_tensor(b, dtype=torch.float32))


def set_linear(params: TensorDict, prefix: tuple, weight, bias) -> None:
    with torch.no_grad():
        params.get((*prefix, "weight")).data.copy_(torch.as_tensor(weight, dtype=torch.float32))
        params.get((*prefix, "bias")).data.copy_(torch.as_tensor(bias, dtype=torch.float32))
