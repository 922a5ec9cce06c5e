"""UpdateStep and MER with ``compile``: the compiled step gives the eager step's results.

Each case starts two copies of one loss from identical state, takes the same steps eagerly and
compiled, and compares losses and parameters. ``aot_eager`` runs dynamo and AOTAutograd (the
graph capture of forward, backward, optimizer and polyak update) without inductor's code
generation; one case uses inductor itself (tiny networks: its compile time is the cost).
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import LossModule, SACLoss, SoftUpdate

from tests.objectives.soc_nets import make_batch, make_loss
from torchrl_options.objectives import (
    ForeachSoftUpdate,
    MetaExperienceReplay,
    UpdateStep,
    compile_kwargs,
)

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def _sac(width: int = 16, activation: type[nn.Module] = nn.Tanh) -> SACLoss:
    spec = Bounded(-1.0, 1.0, (1,))
    mlp = {"num_cells": [width], "activation_class": activation}
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(MLP(in_features=3, out_features=2, **mlp), NormalParamExtractor()),
            ["observation"], ["loc", "scale"],
        ),
        in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal, return_log_prob=True,
    )  # fmt: skip
    qvalue = ValueOperator(MLP(in_features=4, out_features=1, **mlp), ["observation", "action"])
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2")
    loss.make_value_estimator(gamma=0.9)
    return loss


def target_network_state(loss) -> dict[str, torch.Tensor]:
    """Copies of the loss's target-network tensors (not e.g. ``SACLoss``'s ``target_entropy``)."""
    return {
        k: v.clone()
        for k, v in loss.state_dict().items()
        if k.startswith("target_") and "_params." in k
    }


def _sac_batch(b: int = 32, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, 3, generator=g),
            "action": torch.rand(b, 1, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(b, 3, generator=g),
                "reward": torch.randn(b, 1, generator=g),
                "done": torch.zeros(b, 1, dtype=torch.bool),
                "terminated": torch.zeros(b, 1, dtype=torch.bool),
            },
        },
        [b],
    )


def _steppers(loss, compile, target_updater=SoftUpdate):
    steps = []
    for compiled in (False, compile):
        copy_ = copy.deepcopy(loss)
        optim = torch.optim.Adam(copy_.parameters(), lr=1e-2)
        steps.append(
            (
                copy_,
                UpdateStep(
                    copy_,
                    optim,
                    target_updater(copy_, tau=0.1),
                    max_grad_norm=1.0,
                    compile=compiled,
                ),
            )
        )
    return steps


def _run_and_compare(loss, batches, compile, seed=0, target_updater=SoftUpdate):
    (eager_loss, eager), (compiled_loss, compiled) = _steppers(loss, compile, target_updater)
    for batch in batches:
        torch.manual_seed(seed)
        expected = eager(batch.clone())
        torch.manual_seed(seed)
        got = compiled(batch.clone())
        for key in ("loss_actor", "loss_qvalue", "grad_norm"):
            if key in expected.keys():
                torch.testing.assert_close(got[key], expected[key], rtol=1e-4, atol=1e-5)
    for (key, a), b in zip(eager_loss.state_dict().items(), compiled_loss.state_dict().values()):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=key)
    return eager_loss, compiled_loss


def test_compile_kwargs_rejects_other_values():
    assert compile_kwargs(True) == {} and compile_kwargs({"backend": "eager"}, "default") == {
        "backend": "eager"
    }
    with pytest.raises(ValueError, match="compile must be a bool or a dict"):
        compile_kwargs("yes")


def test_cudagraphs_needs_cuda_parameters():
    loss = _sac()
    with pytest.raises(ValueError, match="cudagraphs=True needs CUDA"):
        UpdateStep(loss, torch.optim.Adam(loss.parameters()), cudagraphs=True)


def test_update_step_moves_targets_and_reports_the_unclipped_grad_norm():
    loss = _sac()
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    step = UpdateStep(loss, optim, SoftUpdate(loss, tau=0.5), max_grad_norm=1e-3)
    target = loss.target_qvalue_network_params.clone()
    out = step(_sac_batch())
    assert out["grad_norm"] > 1e-3  # measured before clipping
    moved = [
        not torch.equal(a, b)
        for a, b in zip(
            target.values(True, True), loss.target_qvalue_network_params.values(True, True)
        )
    ]
    assert all(moved)
    assert all(p.grad is None for p in loss.parameters())  # zero_grad(set_to_none=True)


@pytest.mark.parametrize("target_updater", [SoftUpdate, ForeachSoftUpdate])
def test_compiled_soc_step_matches_eager_aot_eager(target_updater):
    # ForeachSoftUpdate (the recipe's) traced inside the compiled step, as SoftUpdate is
    torch.manual_seed(0)
    loss = make_loss(hidden=8, epsilon=0.1)
    loss.make_value_estimator(gamma=0.9)
    batches = [make_batch(batch=16, seed=s) for s in range(2)]
    eager_loss, _ = _run_and_compare(
        loss, batches, {"backend": "aot_eager"}, target_updater=target_updater
    )
    assert not torch.equal(  # it trained
        next(iter(eager_loss.parameters())), next(iter(loss.parameters()))
    )
    initial = target_network_state(loss)
    for key, value in target_network_state(eager_loss).items():  # and moved its targets
        assert not torch.equal(value, initial[key]), key


@pytest.mark.slow
def test_compiled_step_matches_eager_with_inductor():
    # ReLU networks: the step's inductor graph carries ReluBackwardAsSign's rewrite
    torch.manual_seed(0)
    loss = _sac(width=8, activation=nn.ReLU)
    _run_and_compare(loss, [_sac_batch(b=16, seed=s) for s in range(2)], True)


def test_mer_with_a_compiled_loss_matches_eager():
    torch.manual_seed(0)
    base = make_loss(hidden=8, epsilon=0.1)
    base.make_value_estimator(gamma=0.9)
    results = []
    for compiled in (False, {"backend": "aot_eager"}):
        loss = copy.deepcopy(base)
        memory = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=RandomSampler())
        memory.extend(make_batch(batch=32, seed=9))
        mer = MetaExperienceReplay(
            loss, memory, inner_lr=1e-2, within_batch_meta_lr=0.5, across_batch_meta_lr=0.5,
            memory_batch_size=16, max_grad_norm=1.0, extend_buffer=False, compile=compiled,
            generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
        torch.manual_seed(1)
        outs = [mer.update(make_batch(batch=16, seed=s)) for s in range(2)]
        results.append((loss, outs))
    (eager_loss, eager_outs), (compiled_loss, compiled_outs) = results
    for a, b in zip(eager_outs, compiled_outs):
        torch.testing.assert_close(b["current_loss"], a["current_loss"], rtol=1e-4, atol=1e-5)
    for a, b in zip(eager_loss.parameters(), compiled_loss.parameters()):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_training_run_learns_as_the_eager_one_does():
    # The learning smoke test of tests/objectives/test_soc_loss_training.py (constant reward 1,
    # no termination, gamma 0.5: every option is worth 1 / (1 - gamma) = 2), run through
    # UpdateStep eagerly and compiled (aot_eager) from the same initial state.
    torch.manual_seed(0)
    base = make_loss(hidden=16, alpha_init=1e-3, epsilon=0.1)
    base.make_value_estimator(gamma=0.5)
    data = make_batch(batch=64, seed=3)
    data["next", "reward"] = torch.ones(64, 1)
    data["next", "terminated"] = torch.zeros(64, 1, dtype=torch.bool)
    data["next", "done"] = data["next", "terminated"].clone()
    finals = []
    for compiled in (False, {"backend": "aot_eager"}):
        loss = copy.deepcopy(base)
        optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
        step = UpdateStep(loss, optim, SoftUpdate(loss, tau=0.1), compile=compiled)
        torch.manual_seed(1)  # the same actor samples in both runs
        for _ in range(300):
            out = step(data)
        finals.append(out)
    eager, compiled_out = finals
    for out in finals:
        assert abs(out["intra_option_value_mean"].item() - 2.0) < 0.15
        assert abs(out["option_value_mean"].item() - 2.0) < 0.15
    for key in ("intra_option_value_mean", "option_value_mean", "loss_intra_qvalue"):
        torch.testing.assert_close(compiled_out[key], eager[key], rtol=1e-3, atol=1e-3)


def _lazy_sac() -> SACLoss:
    loss = _sac(width=8)
    loss._value_estimator = None  # as built by users who never call make_value_estimator
    return loss


def test_compiled_step_builds_the_lazy_value_estimator_at_construction():
    # LossModule builds its value estimator on first use and registers it as a submodule;
    # built inside the compiled step, it broke the `len(loss._modules)` guard and every graph
    # compiled twice (measured: warm-up 195 s -> 105-129 s for soc_moe, benchmarks/update_speed.py).
    loss = _lazy_sac()
    UpdateStep(loss, torch.optim.Adam(loss.parameters()), compile={"backend": "eager"})
    assert isinstance(loss._value_estimator, torch.nn.Module)
    eager = _lazy_sac()
    UpdateStep(eager, torch.optim.Adam(eager.parameters()))
    assert eager._value_estimator is None  # eager: left to TorchRL's first call


def test_compiled_step_accepts_a_loss_module_without_a_value_estimator():
    class NoBootstrapLoss(LossModule):  # no default_value_estimator: nothing to build
        def __init__(self):
            super().__init__()
            self.net = nn.Linear(3, 1)

        def forward(self, td):
            return TensorDict({"loss_mse": self.net(td["observation"]).pow(2).mean()})

    loss = NoBootstrapLoss()
    UpdateStep(loss, torch.optim.SGD(loss.parameters(), lr=0.1), compile={"backend": "eager"})
    assert loss._value_estimator is None


def test_compiled_mer_builds_the_lazy_value_estimator_at_construction():
    loss = _lazy_sac()
    memory = TensorDictReplayBuffer(storage=LazyTensorStorage(32), sampler=RandomSampler())
    MetaExperienceReplay(loss, memory, inner_lr=1e-2, compile={"backend": "eager"})
    assert loss._value_estimator is not None
    eager = _lazy_sac()
    MetaExperienceReplay(eager, memory, inner_lr=1e-2)
    assert eager._value_estimator is None  # eager: left to TorchRL's first call


@pytest.mark.parametrize("difference", ["device", "names"])
def test_compiled_mer_compiles_the_loss_once_for_current_and_memory_batches(difference):
    # A collector's batch is named ["time"], a storage's sample is not and says device="cpu"
    # where a batch built by hand says None, and the buffer adds its own keys: unless MER gives
    # the compiled loss one key set, device and names, dynamo guards on them and compiles the
    # loss twice (twice the warm-up; every later call checks two cache entries).
    torch.manual_seed(0)
    loss = make_loss(hidden=8, epsilon=0.1)
    loss.make_value_estimator(gamma=0.9)
    memory = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=RandomSampler())
    memory.extend(make_batch(batch=32, seed=9))
    sample = memory.sample(16)
    assert sample.device == torch.device("cpu") and sample.names == [None]
    assert "index" in sample.keys()
    mer = MetaExperienceReplay(
        loss, memory, inner_lr=1e-2, memory_batch_size=16, extend_buffer=False,
        compile={"backend": "eager"}, generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    current = make_batch(batch=16, seed=1)  # device None, no names
    if difference == "names":
        current = current.to("cpu")
        current.names = ["time"]
    names = list(current.names)
    torch._dynamo.reset()
    try:
        with torch._dynamo.config.patch(error_on_recompile=True):
            for _ in range(2):
                out = mer.update(current.clone())
    finally:
        torch._dynamo.reset()
    assert torch.isfinite(out["current_loss"])
    assert current.names == names and current["next"].names == names  # the caller's own
