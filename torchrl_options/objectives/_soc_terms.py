"""The per-sample terms of the Soft Option-Critic loss as tensor functions (paper eqs. 12-17).

Kept apart from the ``LossModule`` plumbing so that each equation reads in a few lines.
"""

from __future__ import annotations

from torch import Tensor
from torchrl.objectives.utils import distance_loss

from torchrl_options.modules.option_selector import epsilon_greedy_probs

__all__ = ["pick_option", "intra_option_bootstrap", "termination_objective", "critic_regression"]


def pick_option(values: Tensor, option: Tensor) -> Tensor:
    """``values [..., *B, n]`` at ``option [*B]`` -> ``[..., *B]`` (leading ensemble dims kept)."""
    index = option.expand(*values.shape[:-1]).unsqueeze(-1)
    return values.gather(-1, index).squeeze(-1)


def intra_option_bootstrap(
    next_option_value: Tensor, termination_prob: Tensor, option: Tensor, epsilon: Tensor | float
) -> Tensor:
    """``U(s', w) = (1 - beta_w(s')) Q(s', w) + beta_w(s') sum_w' pi_Omega(w'|s') Q(s', w')`` (eqs. 12, 15).

    ``pi_Omega`` is the selector's own epsilon-greedy distribution (exact expectation, not an
    argmax); ``epsilon = 0`` gives ``V(s') = max_w Q(s', w)`` (eq. 13).

    Args:
        next_option_value: ``[*B, n]`` option values at ``s'``.
        termination_prob: ``[*B]`` ``beta_w(s')`` of the option ``w`` that was running.
        option: ``[*B]`` the running option ``w``.
        epsilon: of ``pi_Omega``.
    """
    switch_value = (epsilon_greedy_probs(next_option_value, epsilon) * next_option_value).sum(-1)
    keep_value = pick_option(next_option_value, option)
    return (1 - termination_prob) * keep_value + termination_prob * switch_value


def termination_objective(
    termination_prob: Tensor,
    option_value: Tensor,
    option: Tensor,
    termination_reg: Tensor | float,
    not_terminated: Tensor,
) -> tuple[Tensor, Tensor]:
    """``beta_w(s') (Q(s', w) - max_w' Q(s', w') + xi)`` (eq. 17), zero where ``s'`` is terminal.

    ``option_value`` must be detached; returns ``(loss [*B], advantage [*B])``.
    """
    advantage = pick_option(option_value, option) - option_value.max(-1).values
    return termination_prob * (advantage + termination_reg) * not_terminated, advantage


def critic_regression(prediction: Tensor, target: Tensor, loss_function: str) -> Tensor:
    """``sum_i d(Q_i, y)`` over the ensemble dim 0: each critic regresses on its *own* output.

    ``"l2"`` is ``1/2 (Q - y)^2`` (eqs. 14-15), consistent with ``smooth_l1`` near zero.
    """
    target = target.expand_as(prediction)
    if loss_function == "l2":
        return (0.5 * (prediction - target).pow(2)).sum(0)
    return distance_loss(prediction, target, loss_function=loss_function).sum(0)
