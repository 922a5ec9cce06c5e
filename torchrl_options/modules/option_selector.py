"""Call-and-return policy over options: epsilon-greedy on Q_psi, re-selecting only on termination.

Paper §3 (call-and-return execution, pi_Omega epsilon-greedy on the inter-option critic) and
option-critic (Bacon et al. 2017): at step t the previous option w_{t-1} terminates with
probability beta_{w_{t-1}}(s_t); only then (or at the first step of an episode) a new option
is drawn, otherwise w_t = w_{t-1}.
"""

from __future__ import annotations

import numbers

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import EGreedyModule

from torchrl_options._indexing import gather_option
from torchrl_options._specs import check_num_options, check_positive_int, make_option_primer

__all__ = ["OptionSelector", "epsilon_greedy_probs"]


def epsilon_greedy_probs(option_value: torch.Tensor, eps: torch.Tensor | float) -> torch.Tensor:
    """``pi_Omega(w|s) = eps / n + (1 - eps) * 1[w = argmax_w' Q_psi(s, w')]``, ``[*B, n]``.

    The exact expectation over the next option in the intra-option target (paper eq. 15,
    DESIGN.md §4). Ties go to the first maximal option, as ``argmax`` does when acting.

    Examples:
        >>> import torch
        >>> epsilon_greedy_probs(torch.tensor([[1.0, 3.0, 2.0, 0.0]]), 0.2)
        tensor([[0.0500, 0.8500, 0.0500, 0.0500]])
    """
    n = option_value.shape[-1]
    greedy = torch.nn.functional.one_hot(option_value.argmax(-1), n).to(option_value.dtype)
    return eps / n + (1.0 - eps) * greedy


def _check_eps(name: str, value: float) -> float:
    if (
        not isinstance(value, numbers.Real)
        or isinstance(value, bool)
        or not 0.0 <= float(value) <= 1.0
    ):
        raise ValueError(f"{name} must be a float in [0, 1], got {value!r}.")
    return float(value)


class OptionSelector(EGreedyModule):
    """Epsilon-greedy call-and-return option selection (a TorchRL ``EGreedyModule``).

    Reads ``option_value`` (``Q_psi(s_t, .)``, ``[*B, n]``), ``termination_prob``
    (``beta(s_t)``, ``[*B, n]``), ``option`` (read as the previous option ``w_{t-1}``, carried
    by :func:`~torchrl_options.envs.make_option_primer`) and ``is_init`` (from
    ``InitTracker``); writes ``option`` (``w_t``, overwriting ``w_{t-1}`` at the root, so each
    transition stores the option that produced its action) and ``option_terminated``
    (``[*B]`` bool, ``w_{t-1}`` terminated at ``s_t``; ``False`` on ``is_init``, where the
    option is re-selected because the episode starts).

    * ``RANDOM`` exploration (collection): ``terminated ~ Bernoulli(beta_{w_{t-1}}(s_t))``; where
      ``terminated | is_init`` a new option is drawn: uniform with probability ``eps``, else
      ``argmax Q_psi``; elsewhere the previous option is kept.
    * ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` (evaluation): terminate where ``beta > 0.5``,
      greedy option.

    ``eps`` is the live ``EGreedyModule`` buffer (0-dim float tensor) annealed linearly from
    ``eps_init`` to ``eps_end`` over ``annealing_num_steps`` frames by :meth:`step`; the loss
    reads it (``selector.eps``) for the exact expectation of eq. 15 (:func:`epsilon_greedy_probs`).
    ``QValueModule`` is not used: the greedy choice is one ``argmax`` and its extra outputs
    (``action_value``, ``chosen_action_value``) would only cost time in the collector.

    Args:
        num_options: number of options ``n >= 1``.
        eps_init: initial epsilon in ``[0, 1]``. Defaults to 1.0.
        eps_end: final epsilon in ``[0, eps_init]``. Defaults to 0.05.
        annealing_num_steps: frames over which epsilon is annealed (>= 1). Defaults to 10_000.

    Keyword Args:
        option_value_key, termination_key, option_key, is_init_key, terminated_key: keys.
        device: device of the ``eps`` buffers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> selector = OptionSelector(3, eps_init=0.0, eps_end=0.0)
        >>> td = TensorDict(
        ...     option_value=torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]),
        ...     termination_prob=torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
        ...     option=torch.tensor([2, 2]),
        ...     is_init=torch.tensor([[False], [False]]),
        ...     batch_size=[2],
        ... )
        >>> selector(td)["option"]  # kept where beta = 0, greedy re-selection where beta = 1
        tensor([2, 1])
        >>> selector = OptionSelector(3, eps_init=1.0, eps_end=0.1, annealing_num_steps=10)
        >>> selector.step(5)
        >>> round(float(selector.eps), 3)
        0.55
        >>> selector.reset_eps()
        >>> float(selector.eps)
        1.0
    """

    def __init__(
        self,
        num_options: int,
        eps_init: float = 1.0,
        eps_end: float = 0.05,
        annealing_num_steps: int = 10_000,
        *,
        option_value_key: NestedKey = "option_value",
        termination_key: NestedKey = "termination_prob",
        option_key: NestedKey = "option",
        is_init_key: NestedKey = "is_init",
        terminated_key: NestedKey = "option_terminated",
        device: torch.device | str | None = None,
    ) -> None:
        check_num_options(num_options)
        eps_init = _check_eps("eps_init", eps_init)
        eps_end = _check_eps("eps_end", eps_end)
        if eps_end > eps_init:
            raise ValueError(
                f"eps_end must be <= eps_init (epsilon is annealed down), got {eps_end} > {eps_init}."
            )
        check_positive_int("annealing_num_steps", annealing_num_steps)
        spec = Categorical(num_options, shape=(), dtype=torch.int64)
        super().__init__(
            spec, eps_init, eps_end, annealing_num_steps, action_key=option_key, device=device
        )
        self.num_options = num_options
        self.option_value_key = option_value_key
        self.termination_key = termination_key
        self.option_key = option_key
        self.is_init_key = is_init_key
        self.terminated_key = terminated_key
        self.in_keys = [option_value_key, termination_key, option_key, is_init_key]
        self.out_keys = [option_key, terminated_key]

    def step(self, frames: int = 1) -> None:
        """Linear epsilon decay by ``frames`` frames (same schedule as ``EGreedyModule.step``,
        in closed form instead of one tensor op per frame)."""
        decay = frames * (self.eps_init - self.eps_end) / self.annealing_num_steps
        self.eps.data.copy_(torch.maximum(self.eps_end, self.eps - decay))

    def reset_eps(self) -> None:
        """Epsilon back to ``eps_init``: the annealing of :meth:`step` starts again.

        A continual protocol can call it at a task change so that options are explored anew on
        the next task (``continual.reset_exploration`` in ``recipes/continual_soc.py``); the
        loss reads the same buffer, so its eq. 15 expectation follows.
        """
        self.eps.data.copy_(self.eps_init)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer carrying ``option`` across steps (``torchrl_options.envs.make_option_primer``).

        TorchRL's recurrent-module protocol: ``Collector(..., auto_register_policy_transforms=True)``
        appends it (and ``InitTracker``) to an env that lacks them.
        """
        return make_option_primer(self.num_options, option_key=self.option_key)

    def option_probs(self, option_value: torch.Tensor) -> torch.Tensor:
        """``pi_Omega(.|s)`` at the current epsilon, see :func:`epsilon_greedy_probs`."""
        return epsilon_greedy_probs(option_value, self.eps)

    def select(
        self,
        option_value: torch.Tensor,
        termination_prob: torch.Tensor,
        prev_option: torch.Tensor,
        is_init: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The call-and-return step on tensors: ``(option [*B] int64, terminated [*B] bool)``.

        Args:
            option_value: ``Q_psi(s_t, .)``, ``[*B, n]``.
            termination_prob: ``beta(s_t)``, ``[*B, n]``.
            prev_option: ``w_{t-1}``, ``[*B]`` or ``[*B, 1]``.
            is_init: first step of an episode, ``[*B]`` or ``[*B, 1]``.
        """
        n = option_value.shape[-1]
        batch_shape = option_value.shape[:-1]
        # reshape/cast only when needed: each is a dispatcher call at batch 1.
        if prev_option.shape != batch_shape:
            prev_option = prev_option.reshape(batch_shape)
        if prev_option.dtype != torch.int64:
            prev_option = prev_option.long()
        if is_init.shape != batch_shape:
            is_init = is_init.reshape(batch_shape)
        if is_init.dtype != torch.bool:
            is_init = is_init.bool()
        beta_prev = gather_option(termination_prob, prev_option)
        greedy = option_value.argmax(-1)
        if exploration_type() in (ExplorationType.RANDOM, None):
            # *_like draws: same numbers as torch.rand(batch_shape), no size/device parsing.
            terminated = torch.rand_like(beta_prev) < beta_prev
            explore = torch.rand_like(beta_prev) < self.eps
            candidate = torch.where(explore, torch.randint_like(greedy, n), greedy)
        else:
            terminated = beta_prev > 0.5
            candidate = greedy
        option = torch.where(terminated | is_init, candidate, prev_option)
        # On bools ``a > b`` is ``a & ~b``: an option does not "terminate" at an episode start.
        return option, terminated > is_init

    def _get(self, tensordict: TensorDictBase, key: NestedKey, hint: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"OptionSelector needs {key!r} in the tensordict: {hint}.")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        option_value = self._get(
            tensordict, self.option_value_key, "run the option-value critic first"
        )
        termination_prob = self._get(
            tensordict, self.termination_key, "run the termination head first"
        )
        prev_option = self._get(
            tensordict,
            self.option_key,
            "carry it with make_option_primer (make_option_env_transforms)",
        )
        is_init = self._get(tensordict, self.is_init_key, "add torchrl's InitTracker to the env")
        n = option_value.shape[-1]
        if n != self.num_options or termination_prob.shape[-1] != self.num_options:
            raise ValueError(
                f"OptionSelector(num_options={self.num_options}) got {self.option_value_key!r} with {n} and "
                f"{self.termination_key!r} with {termination_prob.shape[-1]} options."
            )
        option, terminated = self.select(option_value, termination_prob, prev_option, is_init)
        tensordict.set(self.option_key, option)
        tensordict.set(self.terminated_key, terminated)
        return tensordict
