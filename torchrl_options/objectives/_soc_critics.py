"""Network evaluations of ``SoftOptionCriticLoss.forward``: the reparametrised actor draw, the
vmapped critic ensembles (online, detached-online and target), the termination network and
the intra-option critics' TD(0) target.

Each function takes the loss module and calls its networks functionally with the loss's
parameter TensorDicts, exactly as ``forward`` would inline; ``forward`` then combines the
results with the per-sample terms of ``_soc_terms``. Private: the functions read the loss's
internals (``*_params``, ``_vmap_*``, ``tensor_keys``) and are not API.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_options.modules import moe_balancing_loss
from torchrl_options.objectives._functional import rsample_with_log_prob
from torchrl_options.objectives._soc_setup import online_critic_params
from torchrl_options.objectives._soc_terms import intra_option_bootstrap, pick_option

if TYPE_CHECKING:
    from torchrl_options.objectives.soc_loss import SoftOptionCriticLoss

__all__ = [
    "sampled_action_terms",
    "critic_predictions",
    "next_option_values",
    "next_termination_prob",
    "intra_option_target",
]


def sampled_action_terms(
    loss: SoftOptionCriticLoss, tensordict: TensorDictBase, option: Tensor, alpha: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One reparametrised draw ``a~ ~ pi_omega(.|s)`` scored by the intra-option critics.

    Returns ``(log_prob, loss_actor, inter_target, balancing)``, each ``[*B]`` but the scalar
    MoE balancing loss of the actor: eq. 16 through the online critics with detached
    parameters (gradient through ``a~``), and eq. 14's target from the target critics (no
    backward through these).
    """
    keys = loss.tensor_keys
    actor_td = tensordict.select(*loss.actor_network.in_keys, strict=False)
    with (
        set_exploration_type(ExplorationType.RANDOM),
        loss.actor_network_params.to_module(loss.actor_network, preserve_module_state=False),
    ):
        dist = loss.actor_network.get_dist(actor_td)
        balancing = moe_balancing_loss(loss.actor_network)
    action, log_prob = rsample_with_log_prob(dist)
    log_prob = log_prob.reshape(option.shape)

    sampled_td = tensordict.select(*loss.intra_qvalue_network.in_keys, strict=False)
    sampled_td.set(keys.action, action)
    q_actor = loss._vmap_intra(sampled_td, loss._cached_detached_intra_params).get(
        keys.intra_option_value
    )
    loss_actor = alpha * log_prob - pick_option(q_actor, option).min(0).values
    with torch.no_grad():
        sampled_td.set(keys.action, action.detach())
        q_target = loss._vmap_intra(sampled_td, loss.target_intra_qvalue_network_params)
        q_target = pick_option(q_target.get(keys.intra_option_value), option).min(0).values
        inter_target = q_target - alpha * log_prob.detach()
    return log_prob, loss_actor, inter_target, balancing


def critic_predictions(
    loss: SoftOptionCriticLoss, tensordict: TensorDictBase, option: Tensor
) -> tuple[Tensor, Tensor]:
    """Each online critic's own prediction on the data at ``option``: ``(intra, inter)``, ``[num_q, *B]``."""
    keys = loss.tensor_keys
    data_td = tensordict.select(*loss.intra_qvalue_network.in_keys, strict=False)
    intra_pred = loss._vmap_intra(data_td, online_critic_params(loss, "intra_qvalue_network")).get(
        keys.intra_option_value
    )
    intra_pred = pick_option(intra_pred, option)
    inter_now = loss._vmap_inter(
        tensordict.select(*loss.inter_qvalue_network.in_keys, strict=False),
        online_critic_params(loss, "inter_qvalue_network"),
    )
    inter_pred = pick_option(inter_now.get(keys.option_value), option)
    return intra_pred, inter_pred


@torch.no_grad()
def next_option_values(
    loss: SoftOptionCriticLoss, next_td: TensorDictBase
) -> tuple[Tensor, Tensor, Tensor]:
    """Inter-option values at ``s'``, ``[*B, n]`` each, without gradient.

    Returns ``(min_j Q_psi_j(s', .), Q_psi_1(s', .), min_j bar Q_psi_j(s', .))``: the online
    min (eq. 17's advantage), the first online critic, which is the module the option selector
    acts with (``pi_Omega`` of eq. 15 is greedy on it), and the target min (eq. 15's values).
    """
    option_value = loss.tensor_keys.option_value
    next_inter_td = next_td.select(*loss.inter_qvalue_network.in_keys, strict=False)
    # two calls: cheaper than concatenating both parameter sets at every update
    online = loss._vmap_inter(next_inter_td, loss._cached_detached_inter_params)
    online = online.get(option_value)
    target = loss._vmap_inter(next_inter_td, loss.target_inter_qvalue_network_params)
    return online.min(0).values, online[0], target.get(option_value).min(0).values


def next_termination_prob(
    loss: SoftOptionCriticLoss, next_td: TensorDictBase, option: Tensor
) -> tuple[Tensor, Tensor]:
    """``beta_omega(s')`` ``[*B]`` from the current termination network (``s'`` and the option
    that was running) and the network's scalar MoE balancing loss."""
    key = loss.tensor_keys.termination_prob
    term_td = next_td.select(*loss.termination_network.in_keys, strict=False)
    with loss.termination_network_params.to_module(
        loss.termination_network, preserve_module_state=False
    ):
        termination_all = loss.termination_network(term_td).get(key)
        balancing = moe_balancing_loss(loss.termination_network)
    expected = (*option.shape, loss.num_options)
    if termination_all.shape != expected:
        raise RuntimeError(
            f"{key} must have shape [*B, num_options]={list(expected)}, "
            f"got {list(termination_all.shape)}."
        )
    return pick_option(termination_all, option), balancing


def intra_option_target(
    loss: SoftOptionCriticLoss,
    tensordict: TensorDictBase,
    next_option_value: Tensor,
    termination_prob: Tensor,
    option: Tensor,
    epsilon: Tensor,
    policy_option_value: Tensor,
) -> Tensor:
    """Eq. 15's target ``[*B]``, detached: the exact expectation of ``next_option_value`` over
    the epsilon-greedy ``pi_Omega`` at ``s'``, greedy on ``policy_option_value``
    (``termination_prob`` is detached here), bootstrapped by the loss's value estimator
    (``r + gamma (1 - terminated) U(s', omega)``)."""
    next_value = intra_option_bootstrap(
        next_option_value,
        termination_prob.detach(),
        option,
        epsilon,
        policy_option_value=policy_option_value,
    )
    reward = tensordict.get(("next", loss.tensor_keys.reward))
    intra_target = loss.value_estimator.value_estimate(
        tensordict, next_value=next_value.reshape(reward.shape)
    )
    return intra_target.reshape(option.shape).detach()
