"""Tests for MetaExperienceReplay: hand-computed MER/eq. 18 updates, TorchRL losses."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import (
    Bounded,
    LazyTensorStorage,
    RandomSampler,
    TensorDictReplayBuffer,
)
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import LossModule, SACLoss, SoftUpdate

from torchrl_options.data import ReservoirWriter
from torchrl_options.objectives import MetaExperienceReplay

# TorchRL warns that targets exist without an updater; the tests check targets explicitly.
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


class LinearRegressionLoss(LossModule):
    """``loss_mse = mean((x w - y)^2)`` with a bias-free linear model; records batch ids."""

    def __init__(self, dim: int = 3, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        self.net = TensorDictModule(nn.Linear(dim, 1, bias=False, dtype=dtype), ["x"], ["pred"])
        self.seen_batch_ids: list[list[int]] = []

    def forward(self, td: TensorDict) -> TensorDict:
        if "batch_id" in td.keys():
            self.seen_batch_ids.append(td["batch_id"].unique().tolist())
        td = self.net(td)
        return TensorDict({"loss_mse": (td["pred"] - td["y"]).pow(2).mean()})

    @property
    def weight(self) -> torch.Tensor:
        return self.net.module.weight


def _reservoir(capacity: int = 1000, seed: int = 0) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity),
        writer=ReservoirWriter(seed=seed),
        sampler=RandomSampler(),
    )


def _regression_batch(n: int, batch_id: int, dim: int = 3, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, dim, generator=g, dtype=torch.float64)
    y = torch.randn(n, 1, generator=g, dtype=torch.float64)
    return TensorDict({"x": x, "y": y, "batch_id": torch.full((n,), batch_id)}, [n])


def _grad(w: torch.Tensor, batch: TensorDict) -> torch.Tensor:
    """Analytic gradient of mean((x w^T - y)^2) w.r.t. the [1, dim] weight."""
    x, y = batch["x"], batch["y"]
    return 2 * ((x @ w.T - y) * x).mean(0, keepdim=True)


def _hessian(batch: TensorDict) -> torch.Tensor:
    x = batch["x"]
    return 2 * x.T @ x / x.shape[0]


def _memory_of_one_item(item: TensorDict, copies: int = 8) -> TensorDictReplayBuffer:
    """A reservoir whose every sample is the same transition, so memory batches are known."""
    rb = _reservoir()
    rb.extend(item.expand(copies).clone())
    return rb


# ---------------------------------------------------------------------------- exact updates
def test_one_batch_one_step_unit_meta_lrs_equal_one_plain_sgd_step():
    loss = LinearRegressionLoss()
    reference = copy.deepcopy(loss)
    rb = _reservoir()
    rb.extend(_regression_batch(20, batch_id=1, seed=1))  # memory exists but k=1 ignores it
    mer = MetaExperienceReplay(
        loss, rb, inner_lr=0.1, num_inner_batches=1, inner_batch_steps=1, extend_buffer=False
    )
    batch = _regression_batch(16, batch_id=0)
    out = mer.update(batch)

    sgd = torch.optim.SGD(reference.parameters(), lr=0.1)
    reference(batch.copy())["loss_mse"].backward()
    sgd.step()
    assert torch.equal(loss.weight, reference.weight)
    assert out["num_memory_batches"] == 0 and out["num_inner_steps"] == 1


@pytest.mark.parametrize("position", ["first", "last"])
def test_within_and_across_batch_reptile_equal_hand_computed_interpolation(position):
    alpha, beta, gamma = 0.1, 0.5, 0.3
    loss = LinearRegressionLoss()
    memory_item = _regression_batch(1, batch_id=1, seed=7)[0]
    current = _regression_batch(16, batch_id=0)
    mer = MetaExperienceReplay(
        loss,
        _memory_of_one_item(memory_item),
        inner_lr=alpha,
        within_batch_meta_lr=beta,
        across_batch_meta_lr=gamma,
        num_inner_batches=2,
        inner_batch_steps=2,
        memory_batch_size=4,
        current_batch_position=position,
        extend_buffer=False,
    )
    memory = memory_item.expand(4)
    theta_0 = loss.weight.detach().clone()
    theta = theta_0
    for _ in range(2):  # s = 2 inner batches of k = 2 SGD steps, then within-batch Reptile
        theta_i0 = theta
        order = [current, memory] if position == "first" else [memory, current]
        for minibatch in order:
            theta = theta - alpha * _grad(theta, minibatch)
        theta = theta_i0 + beta * (theta - theta_i0)
    expected = theta_0 + gamma * (theta - theta_0)

    out = mer.update(current)
    torch.testing.assert_close(loss.weight.detach(), expected, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(out["meta_step_norm"], (expected - theta_0).norm())
    assert out["num_memory_batches"] == 2 and out["num_inner_steps"] == 4


@pytest.mark.parametrize("exact", [False, True])
def test_grad_cosine_is_cosine_of_current_and_memory_gradients(exact):
    alpha = 0.2
    loss = LinearRegressionLoss()
    memory_item = _regression_batch(1, batch_id=1, seed=3)[0]
    current = _regression_batch(16, batch_id=0)
    mer = MetaExperienceReplay(
        loss,
        _memory_of_one_item(memory_item),
        inner_lr=alpha,
        inner_batch_steps=2,
        memory_batch_size=2,
        current_batch_position="first",
        exact_grad_cosine=exact,
        extend_buffer=False,
    )
    theta_0 = loss.weight.detach().clone()
    g_current = _grad(theta_0, current)
    # Reused gradients: the memory gradient was taken after the current batch's SGD step.
    theta_memory = theta_0 if exact else theta_0 - alpha * g_current
    g_memory = _grad(theta_memory, memory_item.expand(2))
    out = mer.update(current)
    cosine = (g_current * g_memory).sum() / (g_current.norm() * g_memory.norm())
    torch.testing.assert_close(out["grad_cosine"], cosine)
    torch.testing.assert_close(out["grad_dot"], (g_current * g_memory).sum())
    assert math.isnan(out["alignment_dot"])


@pytest.mark.parametrize("coef", [0.0, 0.7])
def test_gradient_alignment_step_equals_hand_computed_eq18_gradient(coef):
    alpha = 0.05
    loss = LinearRegressionLoss()
    memory_item = _regression_batch(1, batch_id=1, seed=5)[0]
    current = _regression_batch(16, batch_id=0)
    memory = memory_item.expand(3)
    mer = MetaExperienceReplay(
        loss,
        _memory_of_one_item(memory_item),
        inner_lr=alpha,
        inner_batch_steps=2,
        memory_batch_size=3,
        meta_objective="gradient_alignment",
        alignment_coef=coef,
        extend_buffer=False,
    )
    w = loss.weight.detach().clone()
    g_c, g_m = _grad(w, current), _grad(w, memory)
    # d/dw [L_c + L_m - coef * g_c . g_m] = g_c + g_m - coef * (H_c g_m + H_m g_c)
    eq18_grad = g_c + g_m - coef * (g_m @ _hessian(current) + g_c @ _hessian(memory))
    out = mer.update(current)
    torch.testing.assert_close(loss.weight.detach(), w - alpha * eq18_grad, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(out["alignment_dot"], (g_c * g_m).sum())


def test_meta_optimizer_sgd_at_inner_lr_reproduces_pure_mer_and_adam_differs():
    def run(make_optimizer):
        torch.manual_seed(0)
        loss = LinearRegressionLoss()
        rb = _reservoir(seed=1)
        rb.extend(_regression_batch(64, batch_id=1, seed=2))
        mer = MetaExperienceReplay(
            loss,
            rb,
            inner_lr=0.05,
            within_batch_meta_lr=0.5,
            across_batch_meta_lr=0.7,
            num_inner_batches=2,
            inner_batch_steps=3,
            current_batch_position="first",
            meta_optimizer=make_optimizer(loss),
        )
        for step in range(3):
            mer.update(_regression_batch(16, batch_id=10 + step, seed=10 + step))
        return loss.weight.detach()

    pure = run(lambda loss: None)
    with_sgd = run(lambda loss: torch.optim.SGD(loss.parameters(), lr=0.05))
    with_adam = run(lambda loss: torch.optim.Adam(loss.parameters(), lr=0.05))
    torch.testing.assert_close(with_sgd, pure, rtol=1e-10, atol=1e-12)
    assert not torch.allclose(with_adam, pure, atol=1e-4)
    # a factory over MER's own parameters builds the same optimizer
    adam_factory = run(lambda loss: lambda params: torch.optim.Adam(params, lr=0.05))
    assert torch.equal(adam_factory, with_adam)


def test_inner_gradient_clipping_bounds_the_step_and_update_runs_under_no_grad():
    loss = LinearRegressionLoss()
    batch = _regression_batch(16, batch_id=0)
    batch["y"] = batch["y"] + 100.0  # a huge gradient
    mer = MetaExperienceReplay(
        loss, _reservoir(), inner_lr=0.1, inner_batch_steps=1, max_grad_norm=0.5
    )
    with torch.no_grad():
        out = mer.update(batch)
    torch.testing.assert_close(out["meta_step_norm"], torch.tensor(0.1 * 0.5, dtype=torch.float64))


# ---------------------------------------------------------------------------- current batch
@pytest.mark.parametrize("position", ["first", "last", "random"])
def test_current_batch_is_used_once_in_every_inner_batch(position):
    loss = LinearRegressionLoss()
    rb = _reservoir()
    s, k = 3, 4
    mer = MetaExperienceReplay(
        loss,
        rb,
        inner_lr=0.01,
        num_inner_batches=s,
        inner_batch_steps=k,
        current_batch_position=position,
        generator=torch.Generator().manual_seed(0),
    )
    for step in range(6):
        loss.seen_batch_ids.clear()
        mer.update(_regression_batch(8, batch_id=step, seed=step))
        seen = loss.seen_batch_ids
        if step == 0:  # empty reservoir: only the current batch, once per inner batch
            assert seen == [[0]] * s
            continue
        assert len(seen) == s * k
        for inner in range(s):
            ids = seen[inner * k : (inner + 1) * k]
            assert ids.count([step]) == 1, ids
            assert all(step not in batch_ids for batch_ids in ids if batch_ids != [step])
    assert rb.writer.num_seen == 6 * 8  # every current batch ended in the reservoir


def test_small_reservoir_uses_only_the_current_batch():
    loss = LinearRegressionLoss()
    rb = _reservoir()
    rb.extend(_regression_batch(5, batch_id=1))
    mer = MetaExperienceReplay(
        loss, rb, inner_lr=0.01, num_inner_batches=2, inner_batch_steps=3, min_memory_size=32
    )
    out = mer.update(_regression_batch(8, batch_id=0))
    assert loss.seen_batch_ids == [[0], [0]]
    assert out["num_memory_batches"] == 0 and math.isnan(out["grad_cosine"])
    assert math.isnan(out["memory_loss"]) and torch.isfinite(out["current_loss"])


# ---------------------------------------------------------------------------- eq. 18 learning
def _two_task_batch(n: int, task: int, generator: torch.Generator) -> TensorDict:
    # Conflicting tasks on shared inputs: y = x1 + x2 vs y = x1 - x2 (x2 scaled by 3).
    x = torch.randn(n, 2, generator=generator)
    if task == 0:
        return TensorDict({"x": x, "y": x[:, :1] + x[:, 1:]}, [n])
    x = x * torch.tensor([1.0, 3.0])
    return TensorDict({"x": x, "y": x[:, :1] - x[:, 1:]}, [n])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_eq18_alignment_raises_gradient_dot_product_over_plain_training(seed):
    def train(alignment_coef: float) -> float:
        torch.manual_seed(seed)
        loss = LinearRegressionLoss(dim=2, dtype=torch.float32)
        generator = torch.Generator().manual_seed(seed)
        rb = _reservoir(seed=seed)
        rb.extend(_two_task_batch(512, 0, generator))  # task A is in memory
        mer = MetaExperienceReplay(
            loss,
            rb,
            inner_lr=0.02,
            inner_batch_steps=2,
            extend_buffer=False,
            meta_objective="gradient_alignment",
            alignment_coef=alignment_coef,
        )
        for _ in range(150):  # now training on task B
            mer.update(_two_task_batch(32, 1, generator))
        task_a, task_b = _two_task_batch(2000, 0, generator), _two_task_batch(2000, 1, generator)
        grad_a = torch.autograd.grad(loss(task_a)["loss_mse"], [loss.weight])[0]
        grad_b = torch.autograd.grad(loss(task_b)["loss_mse"], [loss.weight])[0]
        return (grad_a * grad_b).sum().item()

    plain, aligned = train(0.0), train(0.05)
    assert plain < -5.0  # the tasks interfere under plain replay training
    assert aligned > plain + 5.0, (plain, aligned)


# ---------------------------------------------------------------------------- TorchRL SACLoss
@pytest.fixture(scope="module")
def cartpole_data():
    """Specs and random-policy transitions from real dm_control cartpole-balance physics."""
    from torchrl.envs import CatTensors, Compose, DMControlEnv, DoubleToFloat, TransformedEnv

    env = TransformedEnv(
        DMControlEnv("cartpole", "balance"),
        Compose(
            CatTensors(in_keys=["position", "velocity"], out_key="observation"),
            DoubleToFloat(),
        ),
    )
    torch.manual_seed(0)
    env.set_seed(0)
    data = env.rollout(96)
    spec = env.action_spec
    env.close()
    return spec, data


def _sac_loss(action_spec: Bounded, obs_dim: int = 5, width: int = 16) -> SACLoss:
    act_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        nn.Linear(obs_dim, width), nn.Tanh(), nn.Linear(width, 2 * act_dim), NormalParamExtractor()
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    qvalue = ValueOperator(  # torchrl's MLP concatenates (observation, action)
        MLP(
            in_features=obs_dim + act_dim,
            out_features=1,
            num_cells=[width],
            activation_class=nn.Tanh,
        ),
        in_keys=["observation", "action"],
    )
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=action_spec)
    loss.make_value_estimator(gamma=0.99)
    return loss


def _named_tensors(module: nn.Module, buffers: bool) -> dict[str, torch.Tensor]:
    items = module.named_buffers() if buffers else module.named_parameters()
    return {name: t.detach().clone() for name, t in items}


def test_sac_loss_k1_mer_step_equals_plain_sgd_step_on_all_tensordict_params(cartpole_data):
    spec, data = cartpole_data
    torch.manual_seed(1)
    loss = _sac_loss(spec)
    reference = copy.deepcopy(loss)
    batch = data[:32]
    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.05, inner_batch_steps=1)
    torch.manual_seed(2)  # same reparametrisation noise in both updates
    mer.update(batch)
    torch.manual_seed(2)
    out = reference(batch.copy())
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    torch.optim.SGD(reference.parameters(), lr=0.05).step()
    got, expected = _named_tensors(loss, False), _named_tensors(reference, False)
    assert {n.split(".")[0] for n in got} == {
        "log_alpha",
        "actor_network_params",
        "qvalue_network_params",
    }
    for name in expected:
        assert torch.equal(got[name], expected[name]), name


@pytest.mark.parametrize("meta_objective", ["reptile", "gradient_alignment"])
def test_mer_trains_every_sac_parameter_and_leaves_targets_to_soft_update(
    cartpole_data, meta_objective
):
    spec, data = cartpole_data
    torch.manual_seed(0)
    loss = _sac_loss(spec)
    target_updater = SoftUpdate(loss, tau=0.5)
    rb = _reservoir(capacity=64)
    rb.extend(data[:64].clone())
    mer = MetaExperienceReplay(
        loss,
        rb,
        inner_lr=0.05,
        within_batch_meta_lr=0.5,
        across_batch_meta_lr=0.5,
        num_inner_batches=2,
        inner_batch_steps=3,
        memory_batch_size=16,
        meta_objective=meta_objective,
        alignment_coef=0.1 if meta_objective == "gradient_alignment" else 0.0,
    )
    assert len(mer.params) == len(list(loss.parameters()))
    params_before, targets_before = _named_tensors(loss, False), _named_tensors(loss, True)
    policy_weight = loss.actor_network.module[0].module[0].weight  # what a collector runs

    out = mer.update(data[64:96].clone())

    params_after, targets_after = _named_tensors(loss, False), _named_tensors(loss, True)
    for name, before in params_before.items():  # every element of every ensemble member moves
        assert (params_after[name] != before).all() or before.numel() == 1, name
        assert params_after[name].ne(before).any(), name
    assert torch.equal(policy_weight, params_after["actor_network_params.module.0.module.0.weight"])
    assert all(torch.equal(targets_after[n], t) for n, t in targets_before.items())
    target_updater.step()
    moved = _named_tensors(loss, True)
    assert any(not torch.equal(moved[n], t) for n, t in targets_before.items() if "target_" in n)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "grad_cosine", "meta_step_norm"):
        assert torch.isfinite(out[key]), key
    assert -1.0 <= out["grad_cosine"] <= 1.0
    assert out["num_memory_batches"] == 4
    assert torch.isfinite(out["alignment_dot"]) == (meta_objective == "gradient_alignment")
    assert rb.writer.num_seen == 96


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"inner_lr": 0.0}, "inner_lr"),
        ({"within_batch_meta_lr": 1.5}, "within_batch_meta_lr"),
        ({"across_batch_meta_lr": 0.0}, "across_batch_meta_lr"),
        ({"num_inner_batches": 0}, "num_inner_batches"),
        ({"inner_batch_steps": 0}, "inner_batch_steps"),
        ({"current_batch_position": "middle"}, "current_batch_position"),
        ({"meta_objective": "adam"}, "meta_objective"),
        ({"alignment_coef": 0.1}, "alignment_coef"),
        ({"max_grad_norm": -1.0}, "max_grad_norm"),
    ],
)
def test_bad_arguments_raise_at_construction_naming_them(kwargs, name):
    arguments = {"inner_lr": 0.1, **kwargs}
    with pytest.raises(ValueError, match=name):
        MetaExperienceReplay(LinearRegressionLoss(), _reservoir(), **arguments)


def test_meta_optimizer_missing_parameters_and_unflat_batch_raise():
    loss = LinearRegressionLoss()
    with pytest.raises(ValueError, match="meta_optimizer"):
        MetaExperienceReplay(
            loss,
            _reservoir(),
            inner_lr=0.1,
            meta_optimizer=torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=0.1),
        )
    shared = nn.Parameter(torch.zeros(4))
    aliased = nn.ParameterList([shared, nn.Parameter(shared.data[:2])])
    with pytest.raises(ValueError, match="share memory"):
        MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, parameters=aliased)
    disjoint = nn.ParameterList([nn.Parameter(shared.data[:2]), nn.Parameter(shared.data[2:])])
    assert (
        len(MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, parameters=disjoint).params) == 2
    )
    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1)
    with pytest.raises(ValueError, match="flat"):
        mer.update(_regression_batch(8, 0).reshape(2, 4))


def test_meta_optimizer_factory_is_built_over_mer_params_and_checked():
    loss = LinearRegressionLoss()
    seen = []

    def factory(params):
        seen.append(params)
        return torch.optim.Adam(params, lr=1e-3)

    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, meta_optimizer=factory)
    assert len(seen) == 1 and [id(p) for p in seen[0]] == [id(p) for p in mer.params]
    assert isinstance(mer.meta_optimizer, torch.optim.Adam)
    held = mer.meta_optimizer.param_groups[0]["params"]
    assert [id(p) for p in held] == [id(p) for p in mer.params]
    # a class is a factory too (its default hyper-parameters)
    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, meta_optimizer=torch.optim.SGD)
    assert isinstance(mer.meta_optimizer, torch.optim.SGD)


@pytest.mark.parametrize(
    "meta_optimizer, error, match",
    [
        ("adam", TypeError, "meta_optimizer must be None, a torch.optim.Optimizer"),
        (0.1, TypeError, "meta_optimizer must be None"),
        (lambda params: params, TypeError, "meta_optimizer: the factory must return"),
        (
            lambda params: torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=0.1),
            ValueError,
            "1 are missing and 1 other",
        ),
        (
            lambda params: torch.optim.SGD([*params, nn.Parameter(torch.zeros(1))], lr=0.1),
            ValueError,
            "0 are missing and 1 other trainable",
        ),
    ],
)
def test_bad_meta_optimizer_raises_at_construction_and_when_set(meta_optimizer, error, match):
    loss = LinearRegressionLoss()
    with pytest.raises(error, match=match):
        MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, meta_optimizer=meta_optimizer)
    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1)
    with pytest.raises(error, match=match):
        mer.meta_optimizer = meta_optimizer  # setting it later runs the same check
    assert mer.meta_optimizer is None


def test_meta_optimizer_may_hold_frozen_tensors_besides_mer_params():
    loss = LinearRegressionLoss()
    frozen = nn.Parameter(torch.zeros(1), requires_grad=False)
    optimizer = torch.optim.SGD([*loss.parameters(), frozen], lr=0.1)
    mer = MetaExperienceReplay(loss, _reservoir(), inner_lr=0.1, meta_optimizer=optimizer)
    assert mer.meta_optimizer is optimizer


# ---------------------------------------------------------------------------- update_from
class _CountingUpdater:
    """A target updater that records, at each step, the buffer length and the loss calls so far."""

    def __init__(self, rb: TensorDictReplayBuffer, loss: LinearRegressionLoss) -> None:
        self.rb, self.loss, self.calls = rb, loss, []

    def step(self) -> None:
        self.calls.append((len(self.rb), len(self.loss.seen_batch_ids)))


def _collected(n: int, first_id: int, seed: int) -> TensorDict:
    """A batch whose every row has its own ``batch_id`` (first_id, first_id + 1, ...)."""
    batch = _regression_batch(n, batch_id=0, seed=seed)
    batch["batch_id"] = torch.arange(first_id, first_id + n)
    return batch


def test_update_from_draws_current_rows_from_collected_and_extends_once_after():
    loss = LinearRegressionLoss()
    rb = _reservoir()
    rb.extend(_regression_batch(32, batch_id=-1, seed=1))  # older memories: id -1
    memory_before = rb[:].clone()
    mer = MetaExperienceReplay(
        loss, rb, inner_lr=0.01, inner_batch_steps=2, current_batch_position="first"
    )  # extend_buffer=True: update_from still leaves the buffer alone during its updates
    extends = []
    extend = rb.extend
    rb.extend = lambda data: extends.append(data.clone()) or extend(data)
    updater = _CountingUpdater(rb, loss)
    collected = _collected(20, first_id=100, seed=2)

    outs = []
    for out in mer.update_from(collected, num_updates=4, batch_size=8, target_updater=updater):
        assert len(rb) == 32 and not extends  # nothing written while updating
        outs.append(out)

    assert len(outs) == 4 and all(int(out["num_inner_steps"]) == 2 for out in outs)
    assert updater.calls == [(32, 2), (32, 4), (32, 6), (32, 8)]  # stepped after each update
    currents, memories = loss.seen_batch_ids[0::2], loss.seen_batch_ids[1::2]
    assert all(set(ids) <= set(range(100, 120)) for ids in currents)  # rows of collected
    assert all(ids == [-1] for ids in memories)  # memories from before this collection
    assert len(extends) == 1 and torch.equal(extends[0]["batch_id"], collected["batch_id"])
    assert len(rb) == 52 and torch.equal(rb[:32]["x"], memory_before["x"])


def test_update_from_equals_the_manual_sequence_for_a_fixed_seed():
    def setup():
        torch.manual_seed(0)
        loss = LinearRegressionLoss()
        rb = _reservoir(seed=3)
        rb.extend(_regression_batch(64, batch_id=-1, seed=1))
        mer = MetaExperienceReplay(
            loss,
            rb,
            inner_lr=0.05,
            within_batch_meta_lr=0.5,
            num_inner_batches=2,
            inner_batch_steps=3,
            memory_batch_size=8,
            extend_buffer=False,
            generator=torch.Generator().manual_seed(5),
            meta_optimizer=lambda params: torch.optim.Adam(params, lr=0.01),
        )
        return loss, rb, mer, _CountingUpdater(rb, loss)

    collections = [_collected(24, first_id=100 * (i + 1), seed=10 + i) for i in range(3)]

    loss, rb, mer, updater = setup()
    torch.manual_seed(42)
    manual = []
    for collected in collections:  # what recipes/continual_soc.py does by hand
        for _ in range(3):
            index = torch.randint(collected.shape[0], (16,), device=collected.device)
            manual.append(mer.update(collected[index]))
            updater.step()
        rb.extend(collected)
    manual_weight, manual_rb, manual_ids = loss.weight.detach().clone(), rb[:], loss.seen_batch_ids

    loss, rb, mer, updater = setup()
    torch.manual_seed(42)
    owned = []
    for collected in collections:
        owned.extend(mer.update_from(collected, 3, 16, target_updater=updater))

    assert torch.equal(loss.weight.detach(), manual_weight)
    assert loss.seen_batch_ids == manual_ids
    assert (rb[:] == manual_rb).all()
    assert len(owned) == len(manual) == 9 and len(updater.calls) == 9
    for got, want in zip(owned, manual):
        assert got.keys() == want.keys()
        for key in want.keys():  # alignment_dot is NaN in reptile mode
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=0, equal_nan=True)


def test_update_from_with_no_updates_only_extends_and_stopping_early_does_not():
    loss = LinearRegressionLoss()
    rb = _reservoir()
    mer = MetaExperienceReplay(loss, rb, inner_lr=0.01)
    assert list(mer.update_from(_collected(10, 0, seed=0), 0, 4)) == []
    assert len(rb) == 10 and loss.seen_batch_ids == []
    for _ in mer.update_from(_collected(10, 10, seed=1), 3, 4):
        break
    assert len(rb) == 10  # an interrupted update_from writes nothing
    empty = _collected(10, 0, seed=0)[:0]
    assert list(mer.update_from(empty, 0, 4)) == [] and len(rb) == 10


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"num_updates": -1}, ValueError, "num_updates must be an int >= 0"),
        ({"num_updates": 1.5}, ValueError, "num_updates must be an int >= 0"),
        ({"batch_size": 0}, ValueError, "batch_size must be an int >= 1"),
        ({"collected": "unflat"}, ValueError, "flat collected data"),
        ({"collected": "empty"}, ValueError, "no collected data"),
        ({"target_updater": object()}, TypeError, "target_updater must be None or have a step"),
    ],
)
def test_update_from_bad_arguments_raise_before_any_update(kwargs, error, match):
    loss = LinearRegressionLoss()
    rb = _reservoir()
    mer = MetaExperienceReplay(loss, rb, inner_lr=0.01)
    collected = _collected(8, 0, seed=0)
    if kwargs.get("collected") == "unflat":
        kwargs["collected"] = collected.reshape(2, 4)
    elif kwargs.get("collected") == "empty":
        kwargs["collected"] = collected[:0]
    arguments = {"collected": collected, "num_updates": 2, "batch_size": 4, **kwargs}
    with pytest.raises(error, match=match):
        mer.update_from(**arguments)  # raised on the call, not on the first next()
    assert len(rb) == 0 and loss.seen_batch_ids == []


def test_update_from_moves_soft_option_critic_targets_like_the_manual_loop():
    from tests.objectives.soc_nets import make_batch, make_loss

    def run(owned: bool):
        torch.manual_seed(0)
        loss = make_loss(hidden=8, fixed_alpha=False)
        loss.make_value_estimator(gamma=0.9)
        target_updater = SoftUpdate(loss, tau=0.5)
        rb = _reservoir(capacity=64)
        rb.extend(make_batch(batch=32, seed=2))
        mer = MetaExperienceReplay(
            loss, rb, inner_lr=0.05, memory_batch_size=8, extend_buffer=False
        )
        collected = make_batch(batch=24, seed=3)
        torch.manual_seed(1)
        if owned:
            list(mer.update_from(collected, 2, 8, target_updater=target_updater))
        else:
            for _ in range(2):
                index = torch.randint(collected.shape[0], (8,), device=collected.device)
                mer.update(collected[index])
                target_updater.step()
            rb.extend(collected)
        return _named_tensors(loss, False), _named_tensors(loss, True), len(rb)

    params, targets, size = run(owned=True)
    want_params, want_targets, want_size = run(owned=False)
    assert size == want_size == 56
    assert all(torch.equal(params[n], t) for n, t in want_params.items())
    assert all(torch.equal(targets[n], t) for n, t in want_targets.items())


# ---------------------------------------------------------------------------- SoftOptionCriticLoss
@pytest.mark.parametrize("meta_objective", ["reptile", "gradient_alignment"])
def test_mer_trains_soft_option_critic_loss_and_leaves_its_targets_alone(meta_objective):
    from tests.objectives.soc_nets import make_batch, make_loss

    torch.manual_seed(0)
    loss = make_loss(hidden=8, fixed_alpha=False)
    loss.make_value_estimator(gamma=0.9)
    reference = copy.deepcopy(loss)
    rb = _reservoir(capacity=64)
    rb.extend(make_batch(batch=64, seed=2))
    mer = MetaExperienceReplay(
        loss,
        rb,
        inner_lr=0.05,
        within_batch_meta_lr=0.5,
        num_inner_batches=2,
        inner_batch_steps=3,
        memory_batch_size=16,
        meta_objective=meta_objective,
        alignment_coef=0.1 if meta_objective == "gradient_alignment" else 0.0,
    )
    groups = {name.split(".")[0] for name, _ in loss.named_parameters()}
    assert groups == {
        "actor_network_params",
        "termination_network_params",
        "intra_qvalue_network_params",
        "inter_qvalue_network_params",
        "log_alpha",
    }
    params_before, targets_before = _named_tensors(loss, False), _named_tensors(loss, True)
    out = mer.update(make_batch(batch=16, seed=3))
    params_after = _named_tensors(loss, False)
    for name, before in params_before.items():
        assert params_after[name].ne(before).any(), name
    assert all(torch.equal(t, _named_tensors(loss, True)[n]) for n, t in targets_before.items())
    for key in ("loss_intra_qvalue", "loss_inter_qvalue", "loss_actor", "loss_termination"):
        assert torch.isfinite(out[key]), key
    assert -1.0 <= out["grad_cosine"] <= 1.0

    # k = 1, beta = gamma = 1: exactly one SGD step on the summed SOC losses.
    batch = make_batch(batch=16, seed=4)
    single = MetaExperienceReplay(reference, _reservoir(), inner_lr=0.05, inner_batch_steps=1)
    expected = copy.deepcopy(reference)
    torch.manual_seed(7)
    single.update(batch)
    torch.manual_seed(7)
    total = sum(v for k, v in expected(batch.copy()).items() if k.startswith("loss_"))
    total.backward()
    torch.optim.SGD(expected.parameters(), lr=0.05).step()
    got, want = _named_tensors(reference, False), _named_tensors(expected, False)
    assert all(torch.equal(got[n], want[n]) for n in want)
