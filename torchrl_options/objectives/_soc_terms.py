"""The per-sample terms of the Soft Option-Critic loss as tensor functions (paper eqs. 12-17).

Kept apart from the ``LossModule`` plumbing so that each equation reads in a few lines.
"""

from __future__ import annotations

from torch import Tensor
from torchrl.objectives.utils import distance_loss

from torchrl_options._indexing import gather_option
from torchrl_options.modules.option_selector import epsilon_greedy_probs

__all__ = ["intra_option_bootstrap", "termination_objective", "critic_regression"]


def intra_option_bootstrap(
    next_option_value: Tensor,
    termination_prob: Tensor,
    option: Tensor,
    epsilon: Tensor | float,
    *,
    policy_option_value: Tensor | None = None,
) -> Tensor:
    """``U(s', w) = (1 - beta_w(s')) Q(s', w) + beta_w(s') sum_w' pi_Omega(w'|s') Q(s', w')`` (eqs. 12, 15).

    ``pi_Omega`` is the selector's own epsilon-greedy distribution (exact expectation, not an
    argmax), greedy on ``policy_option_value``: the values the option selector acts on (the
    online ``Q_psi``), while ``Q`` are the (target) values backed up. ``epsilon = 0`` gives
    ``Q(s', argmax_w Q_policy(s', w))``, which is ``V(s') = max_w Q(s', w)`` (eq. 13) when both
    are the same values.

    Args:
        next_option_value: ``[*B, n]`` option values at ``s'``.
        termination_prob: ``[*B]`` ``beta_w(s')`` of the option ``w`` that was running.
        option: ``[*B]`` the running option ``w``.
        epsilon: of ``pi_Omega``.
        policy_option_value: ``[*B, n]`` values ``pi_Omega`` is greedy on. Defaults to
            ``next_option_value``.

    Examples:
        >>> import torch
        >>> target_q = torch.tensor([[1.0, 3.0]])   # bar Q_psi(s', .)
        >>> online_q = torch.tensor([[2.0, 0.0]])   # Q_psi(s', .): the selector picks option 0
        >>> # beta = 1, eps = 0.5: pi_Omega = [0.75, 0.25] -> 0.75 * 1 + 0.25 * 3
        >>> intra_option_bootstrap(target_q, torch.tensor([1.0]), torch.tensor([1]), 0.5,
        ...                        policy_option_value=online_q)
        tensor([1.5000])
    """
    if policy_option_value is None:
        policy_option_value = next_option_value
    pi_omega = epsilon_greedy_probs(policy_option_value, epsilon)
    switch_value = (pi_omega * next_option_value).sum(-1)
    keep_value = gather_option(next_option_value, option)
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
    advantage = gather_option(option_value, option) - option_value.max(-1).values
    return termination_prob * (advantage + termination_reg) * not_terminated, advantage


def critic_regression(prediction: Tensor, target: Tensor, loss_function: str) -> Tensor:
    """``sum_i d(Q_i, y)`` over the ensemble dim 0: each critic regresses on its *own* output.

    ``"l2"`` is ``1/2 (Q - y)^2`` (eqs. 14-15), consistent with ``smooth_l1`` near zero.
    """
    target = target.expand_as(prediction)
    if loss_function == "l2":
        return (0.5 * (prediction - target).pow(2)).sum(0)
    return distance_loss(prediction, target, loss_function=loss_function).sum(0)
