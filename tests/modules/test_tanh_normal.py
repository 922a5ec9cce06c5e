"""SquashedGaussianActor's direct TanhNormal sampling against torchrl's own TanhNormal path."""

import math

import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_options.modules import SquashedGaussianActor

RANDOM, DETERMINISTIC = ExplorationType.RANDOM, ExplorationType.DETERMINISTIC


class _Params(torch.nn.Module):
    """``loc``/``scale`` as parameters, so the test can set them and read their gradients."""

    def __init__(self, loc, scale):
        super().__init__()
        self.loc = torch.nn.Parameter(loc.clone())
        self.scale = torch.nn.Parameter(scale.clone())

    def forward(self, observation):
        return self.loc + 0 * observation, self.scale + 0 * observation


def _pair(loc, scale, low, high, **kwargs):
    """(ours, stock): the same ``_Params`` behind a SquashedGaussianActor and a ProbabilisticActor."""
    params = _Params(loc, scale)
    module = TensorDictModule(params, in_keys=["observation"], out_keys=["loc", "scale"])
    actors = []
    for cls in (SquashedGaussianActor, ProbabilisticActor):
        actors.append(
            cls(
                module,
                in_keys=["loc", "scale"],
                out_keys=["action"],
                spec=Bounded(low, high, shape=loc.shape[-1:]),
                distribution_class=TanhNormal,
                distribution_kwargs={"low": low, "high": high, **kwargs},
                return_log_prob=True,
            )
        )
    return params, actors


def _run(actor, td, mode, seed=0):
    torch.manual_seed(seed)
    with set_exploration_type(mode):
        return actor(td.clone())


BOUNDS = [
    (torch.tensor(-1.0), torch.tensor(1.0)),  # TanhNormal skips its affine map here
    (torch.tensor([-2.0, 0.0, -1.0]), torch.tensor([1.0, 3.0, 4.0])),
]


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
@pytest.mark.parametrize("bounds", BOUNDS, ids=["unit", "asymmetric"])
@pytest.mark.parametrize("batch", [(), (5,), (4, 3)], ids=str)
def test_same_action_and_log_prob_as_torchrl(mode, bounds, batch):
    torch.manual_seed(1)
    loc, scale = torch.randn(*batch, 3), torch.rand(*batch, 3) + 0.1
    _, (ours, stock) = _pair(loc, scale, *bounds)
    td = TensorDict(observation=torch.zeros(*batch, 3), batch_size=batch)
    a, b = _run(ours, td, mode), _run(stock, td, mode)
    assert set(a.keys()) == set(b.keys())
    assert torch.equal(a["action"], b["action"])  # the same generator stream and rounding
    torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"])
    assert a["action_log_prob"].shape == batch


def test_hand_computed_log_prob_one_dimension():
    # DETERMINISTIC, loc = 0.5, scale = 2, bounds [0, 4]: action = 2 + 2 tanh(0.5),
    # log pi = log N(0.5; 0.5, 2) - log(1 - tanh(0.5)^2) - log 2.
    loc, scale = torch.tensor([0.5]), torch.tensor([2.0])
    _, (ours, _) = _pair(loc, scale, torch.tensor(0.0), torch.tensor(4.0))
    out = _run(ours, TensorDict(observation=torch.zeros(1)), DETERMINISTIC)
    expected = -math.log(2.0) - 0.5 * math.log(2 * math.pi)
    expected -= math.log(1 - math.tanh(0.5) ** 2) + math.log(2.0)
    assert out["action"].item() == pytest.approx(2 + 2 * math.tanh(0.5), abs=1e-6)
    assert out["action_log_prob"].item() == pytest.approx(expected, abs=1e-5)


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_saturated_tanh_matches_torchrl(mode):
    # |loc| = 20: tanh rounds to +-1 and is clamped; RANDOM scores the pre-tanh draw, as
    # torchrl's SafeProbabilisticModule does, DETERMINISTIC the clamped atanh as log_prob does.
    loc, scale = torch.tensor([[20.0, -20.0, 0.3]]), torch.tensor([[0.1, 0.1, 0.5]])
    _, (ours, stock) = _pair(loc, scale, *BOUNDS[1])
    td = TensorDict(observation=torch.zeros(1, 3), batch_size=[1])
    a, b = _run(ours, td, mode), _run(stock, td, mode)
    assert torch.equal(a["action"], b["action"])
    assert torch.isfinite(a["action_log_prob"]).all()
    torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"])


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_gradients_match_torchrl(mode):
    torch.manual_seed(2)
    loc, scale = torch.randn(6, 3), torch.rand(6, 3) + 0.2
    loc[0, 0] = 25.0  # a saturated entry: safetanh's gradient passes the clamp
    grads = []
    for actor_index in (0, 1):
        params, actors = _pair(loc, scale, *BOUNDS[1])
        td = TensorDict(observation=torch.zeros(6, 3), batch_size=[6])
        out = _run(actors[actor_index], td, mode)
        (out["action"].pow(2).sum() + out["action_log_prob"].sum()).backward()
        grads.append((params.loc.grad, params.scale.grad))
    for ours, reference in zip(*grads):
        torch.testing.assert_close(ours, reference)


def test_float64():
    loc, scale = torch.randn(4, 2, dtype=torch.float64), torch.rand(4, 2, dtype=torch.float64)
    low, high = torch.tensor(-1.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64)
    _, (ours, stock) = _pair(loc, scale + 0.1, low, high)
    td = TensorDict(observation=torch.zeros(4, 2, dtype=torch.float64), batch_size=[4])
    a, b = _run(ours, td, RANDOM), _run(stock, td, RANDOM)
    assert a["action"].dtype == torch.float64 and torch.equal(a["action"], b["action"])
    torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"])


def _count_tanh_normals(monkeypatch):
    built = []
    init = TanhNormal.__init__

    def counting_init(self, *args, **kwargs):
        built.append(1)
        init(self, *args, **kwargs)

    monkeypatch.setattr(TanhNormal, "__init__", counting_init)
    return built


def test_direct_path_builds_no_distribution(monkeypatch):
    built = _count_tanh_normals(monkeypatch)
    _, (ours, _) = _pair(torch.zeros(2), torch.ones(2), *BOUNDS[0])
    td = TensorDict(observation=torch.zeros(2))
    for mode in (RANDOM, DETERMINISTIC, None):  # None: the module's default, DETERMINISTIC
        with set_exploration_type(mode):
            ours(td.clone())
    assert built == []
    ours.get_dist(td.clone())  # everything else is torchrl's
    assert built == [1]


@pytest.mark.parametrize(
    "change",
    ["tanh_loc", "safe", "validate_args", "hook", "mean_mode"],
)
def test_unsupported_settings_use_torchrl(monkeypatch, change):
    torch.manual_seed(3)
    loc, scale = torch.randn(5, 3) * 3, torch.rand(5, 3) + 0.1
    kwargs = {"tanh_loc": True} if change == "tanh_loc" else {}
    _, (ours, stock) = _pair(loc, scale, *BOUNDS[1], **kwargs)
    mode = ExplorationType.MEAN if change == "mean_mode" else RANDOM
    if change == "safe":
        ours.module[-1].safe = stock.module[-1].safe = True
        # SafeProbabilisticModule projects through a forward hook registered at construction
        from torchrl.modules.tensordict_module.probabilistic import _forward_hook_safe_action

        for actor in (ours, stock):
            actor.module[-1].register_forward_hook(_forward_hook_safe_action)
    if change == "validate_args":
        monkeypatch.setattr(D.Distribution, "_validate_args", True)
    if change == "hook":
        for actor in (ours, stock):
            actor.module[-1].register_forward_hook(lambda module, args, out: out)
    built = _count_tanh_normals(monkeypatch)
    td = TensorDict(observation=torch.zeros(5, 3), batch_size=[5])
    a, b = _run(ours, td, mode), _run(stock, td, mode)
    assert len(built) == 2  # one distribution each: ours fell back to torchrl's path
    torch.testing.assert_close(a["action"], b["action"])
    torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"])


def test_bounds_modified_in_place_are_picked_up():
    low, high = torch.tensor(-1.0), torch.tensor(1.0)
    _, (ours, _) = _pair(torch.zeros(1), torch.ones(1), low, high)
    td = TensorDict(observation=torch.zeros(1))
    assert _run(ours, td, DETERMINISTIC)["action"].item() == 0.0
    ours.module[-1].distribution_kwargs["high"].fill_(3.0)  # mid 1, half 2
    out = _run(ours, td, DETERMINISTIC)
    assert out["action"].item() == 1.0
    assert out["action_log_prob"].item() == pytest.approx(
        -0.5 * math.log(2 * math.pi) - math.log(2.0), abs=1e-6
    )


def test_bad_bounds_raise_like_torchrl():
    _, (ours, _) = _pair(torch.zeros(1), torch.ones(1), torch.tensor(1.0), torch.tensor(1.0))
    with pytest.raises(RuntimeError, match="high values must be strictly greater"):
        _run(ours, TensorDict(observation=torch.zeros(1)), RANDOM)
