"""Soft Option-Critic loss: a TorchRL ``LossModule`` for SOC with double Q at both levels.

Paper §3 (eqs. 14-17) and appendix 7.1 of *Sharing Skills in Continual Learning*; the exact
targets are in DESIGN.md §4. Modelled on :class:`torchrl.objectives.SACLoss`: the network
evaluations of ``forward`` are private methods, the per-sample equations are the pure
functions of ``_soc_terms``.

The critic ensembles keep the module the user passed as their live member 0, and the tensors a
critic shares with the actor or the termination network live (``_live_critic_ensembles``);
the argument checks are in ``_soc_checks``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator

from torchrl_options._indexing import gather_option
from torchrl_options.modules import moe_balancing_loss
from torchrl_options.objectives._functional import cache_values as _cache_values
from torchrl_options.objectives._functional import (
    module_is_random,
    rsample_with_log_prob,
    vmap_module,
)
from torchrl_options.objectives._live_critic_ensembles import (
    LiveCriticEnsembles,
    find_shared_tensors,
)
from torchrl_options.objectives._soc_checks import (
    check_arguments,
    check_gamma,
    missing_in_keys,
    parse_epsilon,
    resolve_target_entropy,
    value_estimator_keys,
)
from torchrl_options.objectives._soc_terms import (
    critic_regression,
    intra_option_bootstrap,
    termination_objective,
)

__all__ = ["SoftOptionCriticLoss"]

_LOSSES = ("loss_intra_qvalue", "loss_inter_qvalue", "loss_actor", "loss_termination", "loss_alpha")
_DIAGNOSTICS = ("alpha", "entropy", "epsilon", "termination_prob_mean", "option_value_mean")
_OUT_KEYS = (
    *_LOSSES,
    "loss_balancing",
    *_DIAGNOSTICS,
    "intra_option_value_mean",
    "option_advantage_mean",
)


class SoftOptionCriticLoss(LiveCriticEnsembles, LossModule):
    r"""Soft Option-Critic loss (paper §3, eqs. 14-17; appendix 7.1).

    Two intra-option critics :math:`Q_{\phi_j}(s,\cdot,a)` and two inter-option critics
    :math:`Q_{\psi_j}(s,\cdot)` are vmapped ensembles with polyak target copies (move them with
    :class:`torchrl.objectives.SoftUpdate`). With :math:`\omega` the stored option ``option``,
    one reparametrised draw :math:`\tilde a \sim \pi_\omega(\cdot|s)` and
    :math:`\bar Q_\psi = \min_j \bar Q_{\psi_j}` (target inter-critics):

    * inter-Q (eq. 14): :math:`Q_{\psi_i}(s,\omega) \to \min_j \bar Q_{\phi_j}(s,\omega,\tilde a) - \alpha\log\pi_\omega(\tilde a|s)`;
    * intra-Q (eq. 15): :math:`Q_{\phi_i}(s,\omega,a) \to r + \gamma(1-\text{terminated})\,[(1-\beta_\omega(s'))\bar Q_\psi(s',\omega) + \beta_\omega(s')\sum_{\omega'}\pi_\Omega(\omega'|s')\bar Q_\psi(s',\omega')]`,
      with the exact :math:`\epsilon`-greedy expectation :math:`\pi_\Omega(\omega'|s') = \epsilon/n + (1-\epsilon)\,1[\omega'=\arg\max Q_{\psi_1}(s',\cdot)]`:
      the current policy over options, greedy on the *online* first inter-critic the option
      selector acts with, weighting the target values :math:`\bar Q_\psi` (:math:`\epsilon=0`
      and equal online and target critics give :math:`V_\psi = \max_\omega \bar Q_\psi`, eq. 13),
      and :math:`\beta` from the current termination network, detached;
    * actor (eq. 16): :math:`\alpha\log\pi_\omega(\tilde a|s) - \min_j Q_{\phi_j}(s,\omega,\tilde a)` (online critics, their parameters detached);
    * termination (eq. 17): :math:`\beta_\omega(s')\,(Q_\psi(s',\omega) - \max_{\omega'} Q_\psi(s',\omega') + \xi)`, masked where
      ``terminated`` (no option continues there and :math:`Q_\psi` is never trained on terminal states).
      :math:`Q_\psi` here is the min of the two *online* inter-critics, detached: eq. 17 writes the
      current :math:`Q_\psi`, as in option-critic, the termination follows the policy over options
      without the polyak lag, and the min is the same pessimistic estimate the targets use;
    * temperature: ``loss_alpha`` :math:`= -\log\alpha\,(\log\pi + \mathcal H_{target})` (SAC); with
      ``fixed_alpha`` it carries no gradient;
    * ``loss_balancing``: ``balancing_coef`` times the MoE importance + load loss of the actor's and
      termination network's forward passes in this call (0 without sparse MoE layers; MoE layers
      inside the vmapped critics record nothing).

    Each of the 2 + 2 critics regresses *its own output* on the shared target (the authors' code
    trained the second Q network on the first one's output). ``"l2"`` is :math:`\tfrac12(Q-y)^2`
    as in eqs. 14-15, summed over the critics of a level and averaged over the batch.

    The modules passed as critics stay live: after construction their parameters share storage
    with the first member of each ensemble (:math:`Q_{\phi_1}`, :math:`Q_{\psi_1}`, initialised from
    them), so an option selector built on ``inter_qvalue_network`` acts on the trained
    :math:`Q_{\psi_1}`. Tensors shared with the actor or the termination network are the same
    live tensors in every member (see ``separate_losses``; the second critic then differs from
    the first only in its own tensors, e.g. the readout, which keeps one expert bank per layer
    even with thousands of experts); their target copies move under ``SoftUpdate`` like the
    others. Build optimizers from ``loss.parameters()``, never from the modules.

    Args:
        actor_network: ``ProbabilisticActor`` (TanhNormal, ``return_log_prob=True``) reading
            ``observation`` and ``option``, writing ``action``.
        intra_qvalue_network: reads ``observation`` and ``action``, writes ``intra_option_value``
            ``[*B, n]`` (:math:`Q_\phi(s,\cdot,a)`).
        inter_qvalue_network: reads ``observation``, writes ``option_value`` ``[*B, n]``.
        termination_network: reads ``observation``, writes ``termination_prob`` ``[*B, n]``.

    Keyword Args:
        num_options: number of options ``n >= 1``.
        num_qvalue_nets: critics per level (paper: 2). Defaults to 2.
        epsilon: :math:`\epsilon` of :math:`\pi_\Omega`: a float in [0, 1], or an object with a live
            ``eps`` tensor (e.g. TorchRL's ``EGreedyModule``) that the loss reads at every call so
            that it follows the selector's schedule. Settable: ``loss.epsilon = 0.1``. Defaults to 0.05.
        termination_reg: :math:`\xi` of eq. 17. Defaults to 0.01.
        loss_function: ``"l2"`` (default), ``"smooth_l1"`` or ``"l1"`` for both critic levels.
        alpha_init: initial :math:`\alpha`. Defaults to 1.0.
        fixed_alpha: keep :math:`\alpha` at ``alpha_init``. Defaults to ``False``.
        target_entropy: float, or ``"auto"`` (``-action_dim``, from ``action_spec`` or the actor's spec).
        action_spec: action spec for ``target_entropy="auto"``.
        balancing_coef: weight of the MoE balancing loss. Defaults to 0.01.
        separate_losses: what the critic losses train of the tensors a critic shares with the
            actor or the termination network (the modular option-critic network's expert banks and
            gates, paper §4.3). Shared tensors are never copied: every ensemble member of the
            critic reads the live tensor, so the module the option selector acts with is
            exactly :math:`Q_{\psi_1}` after any number of updates. With ``False`` (default)
            the critic's loss trains them too, so a shared expert bank learns from every
            component that uses it (inter-option values, intra-option policies,
            terminations). With ``True`` the shared expert (and other) tensors are detached in
            the critics and trained by the actor and termination losses only, except the
            tensors of MoE gates: each gate row routes one component and the critic's forward
            only reaches its own rows, which no other loss trains. (Unlike ``SACLoss``, whose
            critics get copies when ``False``: a copy would make the collector act on a
            critic no loss fits.) Defaults to ``False``.
        reduction: ``"mean"`` (default) or ``"sum"`` over the batch.
        deactivate_vmap: loop over ensemble members instead of ``torch.vmap``.

    Value estimator: TD(0) only (``make_value_estimator(gamma=...)``, default gamma 0.99); the
    bootstrap is cut by ``("next", "terminated")``, not by ``done``.

    ``torch.compile``: works. ``torch.compile(loss)`` traces the whole forward as one graph with
    no graph break and matches eager (checked with the eager, aot_eager and inductor backends,
    torch 2.13 CPU; inductor's first call takes about a minute on CPU). ``epsilon`` is read from
    a tensor, so the selector's schedule does not force recompiles; switching between a float
    and a selector does (once).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_options.modules import (make_intra_option_actor, make_intra_option_critic,
        ...     make_option_value_critic, make_termination_head)
        >>> n_obs, n_act, n_opt, B = 3, 2, 2, 4
        >>> spec = Bounded(-1.0, 1.0, (n_act,))
        >>> actor = make_intra_option_actor(n_obs, spec, n_opt, backbone="per_option", num_cells=16)
        >>> intra = make_intra_option_critic(n_obs, spec, n_opt, num_cells=16)
        >>> inter = make_option_value_critic(n_obs, n_opt, num_cells=16)
        >>> term = make_termination_head(n_obs, n_opt, num_cells=16)
        >>> loss = SoftOptionCriticLoss(actor, intra, inter, term, num_options=n_opt, epsilon=0.1)
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, n_obs), "option": torch.randint(n_opt, (B,)),
        ...     "action": torch.rand(B, n_act) * 2 - 1,
        ...     "next": {"observation": torch.randn(B, n_obs), "reward": torch.randn(B, 1),
        ...              "done": torch.zeros(B, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(B, 1, dtype=torch.bool)}}, [B])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_balancing', 'loss_inter_qvalue', 'loss_intra_qvalue', 'loss_termination']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``), defaults from DESIGN.md §3.

        Attributes:
            action: the action taken (and the actor's sample key). Defaults to ``"action"``.
            option: the option that chose ``action``, ``[*B]`` int64. Defaults to ``"option"``.
            intra_option_value: output of the intra-option critic. Defaults to ``"intra_option_value"``.
            option_value: output of the inter-option critic. Defaults to ``"option_value"``.
            termination_prob: output of the termination network. Defaults to ``"termination_prob"``.
            priority: where the intra-critic TD error is written. Defaults to ``"td_error"``.
            reward, done, terminated: read under ``"next"``.
        """

        action: NestedKey = "action"
        option: NestedKey = "option"
        intra_option_value: NestedKey = "intra_option_value"
        option_value: NestedKey = "option_value"
        termination_prob: NestedKey = "termination_prob"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    _schedulable_buffers = frozenset({"termination_reg", "balancing_coef"})

    actor_network: TensorDictModule
    intra_qvalue_network: TensorDictModule
    inter_qvalue_network: TensorDictModule
    termination_network: TensorDictModule
    actor_network_params: TensorDictParams
    intra_qvalue_network_params: TensorDictParams
    inter_qvalue_network_params: TensorDictParams
    termination_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_intra_qvalue_network_params: TensorDictParams
    target_inter_qvalue_network_params: TensorDictParams
    target_termination_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        intra_qvalue_network: TensorDictModule,
        inter_qvalue_network: TensorDictModule,
        termination_network: TensorDictModule,
        *,
        num_options: int,
        num_qvalue_nets: int = 2,
        epsilon: float | nn.Module = 0.05,
        termination_reg: float = 0.01,
        loss_function: str = "l2",
        alpha_init: float = 1.0,
        fixed_alpha: bool = False,
        target_entropy: float | str = "auto",
        action_spec: TensorSpec | None = None,
        balancing_coef: float = 0.01,
        separate_losses: bool = False,
        reduction: str = "mean",
        deactivate_vmap: bool = False,
    ) -> None:
        check_arguments(
            num_options=num_options,
            num_qvalue_nets=num_qvalue_nets,
            loss_function=loss_function,
            reduction=reduction,
            alpha_init=alpha_init,
            balancing_coef=balancing_coef,
            termination_reg=termination_reg,
        )
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.num_options = num_options
        self.num_qvalue_nets = num_qvalue_nets
        self.loss_function = loss_function
        self.reduction = reduction
        self.deactivate_vmap = deactivate_vmap
        self.fixed_alpha = fixed_alpha

        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(termination_network, "termination_network")
        policy_params = list(actor_network.parameters()) + list(termination_network.parameters())
        sources = {
            "actor_network_params": actor_network,
            "termination_network_params": termination_network,
        }
        # Tensors shared with the actor or the termination network stay the live tensors in every
        # ensemble member (compare_against: expanded views, not resampled copies); whether the
        # critic's loss trains them is decided per forward (_online_critic_params).
        self.__dict__["_shared_tensors"] = {}
        for module, name in (
            (intra_qvalue_network, "intra_qvalue_network"),
            (inter_qvalue_network, "inter_qvalue_network"),
        ):
            self.__dict__["_shared_tensors"][name] = find_shared_tensors(
                module, sources, separate_losses
            )
            self.convert_to_functional(
                module,
                name,
                num_qvalue_nets,
                create_target_params=True,
                compare_against=policy_params,
            )
            self._setup_first_member(name, module, set(policy_params))
        self.separate_losses = separate_losses
        self._bind_first_members()
        self._register_shared_state_dict_hooks()

        device = next(iter(self.parameters()), torch.empty(())).device
        log_alpha = torch.tensor(math.log(alpha_init), device=device)
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.register_parameter("log_alpha", nn.Parameter(log_alpha))
        self.register_buffer(
            "target_entropy",
            torch.tensor(
                resolve_target_entropy(
                    target_entropy, action_spec, actor_network, self.tensor_keys.action
                ),
                device=device,
            ),
        )
        self.register_buffer("termination_reg", torch.tensor(float(termination_reg), device=device))
        self.register_buffer("balancing_coef", torch.tensor(float(balancing_coef), device=device))
        self.register_buffer("_epsilon", torch.zeros((), device=device))
        self.epsilon = epsilon
        self._make_vmap()
        sample_keys = getattr(actor_network, "dist_sample_keys", None)
        if sample_keys and len(sample_keys) == 1:
            self.set_keys(action=sample_keys[0])

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        if "_first_member_keys" in self.__dict__:
            self._bind_first_members()  # device/dtype moves re-allocate the ensembles
        return out

    def _make_vmap(self) -> None:
        kwargs = {"randomness": self.vmap_randomness, "pseudo_vmap": self.deactivate_vmap}
        self._vmap_intra = vmap_module(self.intra_qvalue_network, (None, 0), **kwargs)
        self._vmap_inter = vmap_module(self.inter_qvalue_network, (None, 0), **kwargs)

    @property
    def vmap_randomness(self) -> str:
        """``"different"`` when a critic draws random numbers (dropout, noisy MoE gates), else ``"error"``."""
        if self._vmap_randomness is None:
            random = module_is_random(self.intra_qvalue_network) or module_is_random(
                self.inter_qvalue_network
            )
            self._vmap_randomness = "different" if random else "error"
        return self._vmap_randomness

    # --- epsilon of pi_Omega ----------------------------------------------------------------
    @property
    def epsilon(self) -> Tensor:
        """:math:`\\epsilon` of the :math:`\\epsilon`-greedy :math:`\\pi_\\Omega`, read live from the selector if one was given."""
        source = self.__dict__.get("_epsilon_source")
        if source is not None:
            return torch.as_tensor(source.eps).to(self._epsilon)
        return self._epsilon

    def __setattr__(self, name: str, value) -> None:
        if name == "epsilon":  # nn.Module.__setattr__ would register a selector as a submodule
            self._set_epsilon(value)
            return
        super().__setattr__(name, value)

    def _set_epsilon(self, value: float | nn.Module) -> None:
        fixed, source = parse_epsilon(value)
        if fixed is not None:
            self._epsilon.fill_(fixed)
        # kept out of the module tree: the selector's networks are not this loss's parameters
        self.__dict__["_epsilon_source"] = source

    @property
    @_cache_values
    def _cached_detached_intra_params(self) -> TensorDictBase:
        # shares storage with the parameters: stays in step with the optimizer
        return self.intra_qvalue_network_params.detach()

    @property
    @_cache_values
    def _cached_detached_inter_params(self) -> TensorDictBase:
        return self.inter_qvalue_network_params.detach()

    @property
    def _alpha(self) -> Tensor:
        with torch.no_grad():
            return self.log_alpha.exp()

    # --- keys and value estimator -----------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(**value_estimator_keys(self.tensor_keys))
        self._set_in_keys()

    def make_value_estimator(
        self, value_type: ValueEstimators | None = None, **hyperparams
    ) -> SoftOptionCriticLoss:
        """TD(0) estimator (``gamma`` in [0, 1], default 0.99); eq. 15's bootstrap value is passed to it directly."""
        if "gamma" in hyperparams:
            check_gamma(hyperparams["gamma"])
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=(ValueEstimators.TD0,),
            tensor_keys=value_estimator_keys(self.tensor_keys),
            value_network=None,
            **hp,
        )
        return self

    def _set_in_keys(self) -> None:
        # Every key forward reads, without duplicates: the loss's own keys and the networks'
        # in_keys (the inter-option critic and termination network also under "next").
        keys = self.tensor_keys
        inter_in, term_in = self.inter_qvalue_network.in_keys, self.termination_network.in_keys
        in_keys = [
            keys.action,
            keys.option,
            ("next", keys.reward),
            ("next", keys.done),
            ("next", keys.terminated),
            *self.actor_network.in_keys,
            *self.intra_qvalue_network.in_keys,
            *inter_in,
            *[("next", key) for key in [*inter_in, *term_in]],
        ]
        self._in_keys = list(dict.fromkeys(in_keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            self._out_keys = list(_OUT_KEYS)
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    # --- the loss -----------------------------------------------------------------------------
    def _option(self, tensordict: TensorDictBase) -> Tensor:
        option = tensordict.get(self.tensor_keys.option)
        if option.shape != tensordict.shape and option.shape == (*tensordict.shape, 1):
            option = option.squeeze(-1)
        return option.long()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The losses and diagnostics of ``out_keys`` for a batch holding ``loss.in_keys``
        (``("next", "terminated")`` may be left out: ``("next", "done")`` stands in).

        Raises:
            KeyError: naming the missing keys and ``loss.in_keys`` when the batch lacks some.
        """
        try:
            return self._loss(tensordict)
        except (KeyError, AttributeError, TypeError, RuntimeError) as err:
            # Checked only on failure: the happy path pays nothing. A missing key surfaces
            # as whatever the first reader of None raises ('NoneType' has no attribute ...).
            missing = missing_in_keys(tensordict, self.in_keys, self.tensor_keys)
            if missing:
                raise KeyError(
                    f"{type(self).__name__}: the batch is missing {missing}; the loss reads "
                    f"loss.in_keys={self.in_keys} (rename them with loss.set_keys(...))."
                ) from err
            raise

    def _loss(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        option = self._option(tensordict)
        batch = option.shape
        next_td = tensordict.get("next")
        alpha = self._alpha

        # One reparametrised draw a~ ~ pi_omega(.|s_t): eq. 16 (online critics, detached
        # parameters, gradient through a~) and the eq. 14 target (target critics, no backward).
        log_prob, loss_actor, inter_target, balancing = self._sampled_action_terms(
            tensordict, option, alpha
        )
        # Online critics on the data: each critic's own prediction, [num_q, *B].
        intra_pred, inter_pred = self._critic_predictions(tensordict, option)
        # Q_psi(s', .) (online, eq. 17) and bar Q_psi(s', .) (target, eq. 15), no gradient.
        inter_next_online, inter_next_policy, inter_next_target = self._next_option_values(next_td)
        # beta_omega(s') from the current termination network (s' and the option that was running).
        termination_prob, termination_balancing = self._next_termination_prob(next_td, option)
        balancing = balancing + termination_balancing

        # eq. 15: exact expectation over the epsilon-greedy pi_Omega at s' (greedy on the online
        # Q_psi_1 the selector acts with) of the target values, beta detached.
        epsilon = self.epsilon
        intra_target = self._intra_option_target(
            tensordict,
            inter_next_target,
            termination_prob,
            option,
            epsilon,
            inter_next_policy,
        )

        # eq. 17 with detached online critics; terminal s' carry no termination decision.
        terminated = next_td.get(keys.terminated, None)
        if terminated is None:
            terminated = next_td.get(keys.done)
        loss_termination, advantage = termination_objective(
            termination_prob,
            inter_next_online,
            option,
            self.termination_reg,
            ~terminated.reshape(batch),
        )
        loss_intra = critic_regression(intra_pred, intra_target, self.loss_function)
        loss_inter = critic_regression(inter_pred, inter_target, self.loss_function)
        loss_alpha = -self.log_alpha * (log_prob.detach() + self.target_entropy)
        tensordict.set(keys.priority, (intra_pred - intra_target).detach().abs().max(0).values)

        reduce = self._reduce_loss
        out = {
            "loss_intra_qvalue": reduce(loss_intra, tensordict=tensordict),
            "loss_inter_qvalue": reduce(loss_inter, tensordict=tensordict),
            "loss_actor": reduce(loss_actor, tensordict=tensordict),
            "loss_termination": reduce(loss_termination, tensordict=tensordict),
            "loss_alpha": reduce(loss_alpha, tensordict=tensordict),
            "loss_balancing": self.balancing_coef * balancing,
            "alpha": alpha,
            "entropy": -log_prob.detach().mean(),
            "epsilon": epsilon.detach().clone(),
            "termination_prob_mean": termination_prob.detach().mean(),
            "option_value_mean": inter_pred.detach().mean(),
            "intra_option_value_mean": intra_pred.detach().mean(),
            "option_advantage_mean": advantage.mean(),
        }
        td_out = TensorDict(out, batch_size=[])
        self._clear_weakrefs(
            tensordict,
            td_out,
            "actor_network_params",
            "termination_network_params",
            "intra_qvalue_network_params",
            "inter_qvalue_network_params",
            "target_intra_qvalue_network_params",
            "target_inter_qvalue_network_params",
        )
        return td_out

    # --- network evaluations of forward ---------------------------------------------------------
    def _sampled_action_terms(
        self, tensordict: TensorDictBase, option: Tensor, alpha: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One reparametrised draw ``a~ ~ pi_omega(.|s)`` scored by the intra-option critics.

        Returns ``(log_prob, loss_actor, inter_target, balancing)``, each ``[*B]`` but the
        scalar MoE balancing loss of the actor: eq. 16 through the online critics with detached
        parameters (gradient through ``a~``), and eq. 14's target from the target critics (no
        backward through these).
        """
        keys = self.tensor_keys
        actor_td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            dist = self.actor_network.get_dist(actor_td)
            balancing = moe_balancing_loss(self.actor_network)
        action, log_prob = rsample_with_log_prob(dist)
        log_prob = log_prob.reshape(option.shape)

        sampled_td = tensordict.select(*self.intra_qvalue_network.in_keys, strict=False)
        sampled_td.set(keys.action, action)
        q_actor = self._vmap_intra(sampled_td, self._cached_detached_intra_params).get(
            keys.intra_option_value
        )
        loss_actor = alpha * log_prob - gather_option(q_actor, option).min(0).values
        with torch.no_grad():
            sampled_td.set(keys.action, action.detach())
            q_target = self._vmap_intra(sampled_td, self.target_intra_qvalue_network_params)
            q_target = gather_option(q_target.get(keys.intra_option_value), option).min(0).values
            inter_target = q_target - alpha * log_prob.detach()
        return log_prob, loss_actor, inter_target, balancing

    def _critic_predictions(
        self, tensordict: TensorDictBase, option: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Each online critic's own prediction on the data at ``option``: ``(intra, inter)``,
        ``[num_q, *B]``."""
        keys = self.tensor_keys
        data_td = tensordict.select(*self.intra_qvalue_network.in_keys, strict=False)
        intra_pred = self._vmap_intra(
            data_td, self._online_critic_params("intra_qvalue_network")
        ).get(keys.intra_option_value)
        intra_pred = gather_option(intra_pred, option)
        inter_now = self._vmap_inter(
            tensordict.select(*self.inter_qvalue_network.in_keys, strict=False),
            self._online_critic_params("inter_qvalue_network"),
        )
        inter_pred = gather_option(inter_now.get(keys.option_value), option)
        return intra_pred, inter_pred

    @torch.no_grad()
    def _next_option_values(self, next_td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """Inter-option values at ``s'``, ``[*B, n]`` each, without gradient.

        Returns ``(min_j Q_psi_j(s', .), Q_psi_1(s', .), min_j bar Q_psi_j(s', .))``: the online
        min (eq. 17's advantage), the first online critic, which is the module the option
        selector acts with (``pi_Omega`` of eq. 15 is greedy on it), and the target min (eq.
        15's values).
        """
        option_value = self.tensor_keys.option_value
        next_inter_td = next_td.select(*self.inter_qvalue_network.in_keys, strict=False)
        # two calls: cheaper than concatenating both parameter sets at every update
        online = self._vmap_inter(next_inter_td, self._cached_detached_inter_params)
        online = online.get(option_value)
        target = self._vmap_inter(next_inter_td, self.target_inter_qvalue_network_params)
        return online.min(0).values, online[0], target.get(option_value).min(0).values

    def _next_termination_prob(
        self, next_td: TensorDictBase, option: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``beta_omega(s')`` ``[*B]`` from the current termination network (``s'`` and the
        option that was running) and the network's scalar MoE balancing loss."""
        key = self.tensor_keys.termination_prob
        term_td = next_td.select(*self.termination_network.in_keys, strict=False)
        with self.termination_network_params.to_module(
            self.termination_network, preserve_module_state=False
        ):
            termination_all = self.termination_network(term_td).get(key)
            balancing = moe_balancing_loss(self.termination_network)
        expected = (*option.shape, self.num_options)
        if termination_all.shape != expected:
            raise RuntimeError(
                f"{key} must have shape [*B, num_options]={list(expected)}, "
                f"got {list(termination_all.shape)}."
            )
        return gather_option(termination_all, option), balancing

    def _intra_option_target(
        self,
        tensordict: TensorDictBase,
        next_option_value: Tensor,
        termination_prob: Tensor,
        option: Tensor,
        epsilon: Tensor,
        policy_option_value: Tensor,
    ) -> Tensor:
        """Eq. 15's target ``[*B]``, detached: the exact expectation of ``next_option_value``
        over the epsilon-greedy ``pi_Omega`` at ``s'``, greedy on ``policy_option_value``
        (``termination_prob`` is detached here), bootstrapped by the value estimator
        (``r + gamma (1 - terminated) U(s', omega)``)."""
        next_value = intra_option_bootstrap(
            next_option_value,
            termination_prob.detach(),
            option,
            epsilon,
            policy_option_value=policy_option_value,
        )
        reward = tensordict.get(("next", self.tensor_keys.reward))
        intra_target = self.value_estimator.value_estimate(
            tensordict, next_value=next_value.reshape(reward.shape)
        )
        return intra_target.reshape(option.shape).detach()
