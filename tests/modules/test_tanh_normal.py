"""SquashedGaussianActor's direct TanhNormal sampling against torchrl's own TanhNormal path."""

import math

import pytest
import torch
import torch.distributions as D
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictParams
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


class _Fn(torch.nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, observation):
        return self.fn(observation)


def _pair(loc, scale, low, high, *, fn=None, actor_kwargs=None, dist_kwargs=None, **kwargs):
    """(ours, stock): the same ``_Params`` behind a SquashedGaussianActor and a ProbabilisticActor.

    ``fn(observation) -> (loc, scale)`` replaces the parameters (non-contiguous or broadcast
    inputs); ``dist_kwargs`` replaces the ``distribution_kwargs`` built from ``low``/``high``.
    """
    params = _Params(loc, scale)
    net = params if fn is None else _Fn(fn)
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    if dist_kwargs is None:
        dist_kwargs = {"low": low, "high": high, **kwargs}
    actor_kwargs = {"return_log_prob": True, **(actor_kwargs or {})}
    actors = []
    for cls in (SquashedGaussianActor, ProbabilisticActor):
        actors.append(
            cls(
                module,
                in_keys=["loc", "scale"],
                out_keys=["action"],
                distribution_class=TanhNormal,
                distribution_kwargs=dist_kwargs,
                **actor_kwargs,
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
    # un-scaling a saturated action by these does not round back to the clamp exactly
    (torch.tensor([-0.3, -5.0, -2.0]), torch.tensor([0.7, 0.1, 1.0])),
]


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
@pytest.mark.parametrize("bounds", BOUNDS, ids=["unit", "asymmetric", "inexact"])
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


@pytest.mark.parametrize("bounds", BOUNDS[1:], ids=["asymmetric", "inexact"])
@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_saturated_tanh_matches_torchrl(mode, bounds):
    # |loc| = 20: tanh rounds to +-1 and is clamped; RANDOM scores the pre-tanh draw, as
    # torchrl's SafeProbabilisticModule does, DETERMINISTIC the clamped atanh as log_prob does.
    loc, scale = torch.tensor([[20.0, -20.0, 8.0]]), torch.tensor([[0.1, 0.1, 0.5]])
    _, (ours, stock) = _pair(loc, scale, *bounds)
    td = TensorDict(observation=torch.zeros(1, 3), batch_size=[1])
    a, b = _run(ours, td, mode), _run(stock, td, mode)
    assert torch.equal(a["action"], b["action"])
    assert torch.isfinite(a["action_log_prob"]).all()
    torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"])


@pytest.mark.parametrize("bounds", BOUNDS[1:], ids=["asymmetric", "inexact"])
@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_gradients_match_torchrl(mode, bounds):
    torch.manual_seed(2)
    loc, scale = torch.randn(6, 3), torch.rand(6, 3) + 0.2
    loc[0, 0], loc[1, 1] = 25.0, -9.0  # saturated: safetanh's gradient passes the clamp
    grads = []
    for actor_index in (0, 1):
        params, actors = _pair(loc, scale, *bounds)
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


def _global_hook():
    return torch.nn.modules.module.register_module_forward_hook(lambda module, args, out: out)


# name -> (_pair keyword arguments, exploration mode, setup(monkeypatch, ours, stock) or None)
FALLBACKS = {
    "tanh_loc": ({"tanh_loc": True}, RANDOM, None),
    "safe_tanh=False": ({"safe_tanh": False}, RANDOM, None),
    "safe=True": (
        {"actor_kwargs": {"safe": True, "spec": Bounded(-1.0, 4.0, shape=(3,))}},
        RANDOM,
        None,
    ),
    "num_samples": ({"actor_kwargs": {"num_samples": 2}}, RANDOM, None),
    "generator": ({"actor_kwargs": {"generator": 7}}, RANDOM, None),
    "MEAN mode": ({}, ExplorationType.MEAN, None),
    "learnable bounds": (
        {"dist_kwargs": {"low": torch.nn.Parameter(BOUNDS[1][0]), "high": BOUNDS[1][1]}},
        RANDOM,
        None,
    ),
    "float64 bounds": (
        {"dist_kwargs": {"low": BOUNDS[1][0].double(), "high": BOUNDS[1][1].double()}},
        RANDOM,
        None,
    ),
    "bounds with a batch dim": (
        {"dist_kwargs": {"low": BOUNDS[1][0][None], "high": BOUNDS[1][1][None]}},
        RANDOM,
        None,
    ),
    "numpy bounds": (
        {"dist_kwargs": {"low": BOUNDS[1][0].numpy(), "high": BOUNDS[1][1].numpy()}},
        RANDOM,
        None,
    ),
    "loc broadcast against scale": (
        {"fn": lambda o: (o[:, :1] + 0.5, o * 0 + 0.7)},
        RANDOM,
        None,
    ),
    "validate_args": (
        {},
        RANDOM,
        lambda mp, *actors: mp.setattr(D.Distribution, "_validate_args", True),
    ),
    "module hook": (
        {},
        RANDOM,
        lambda mp, *actors: [a.module[-1].register_forward_hook(lambda m, i, o: o) for a in actors],
    ),
}


@pytest.mark.parametrize("name", list(FALLBACKS))
def test_unsupported_settings_use_torchrl(monkeypatch, name):
    kwargs, mode, setup = FALLBACKS[name]
    torch.manual_seed(3)
    loc, scale = torch.randn(5, 3) * 3, torch.rand(5, 3) + 0.1
    _, (ours, stock) = _pair(loc, scale, *BOUNDS[1], **kwargs)
    if setup is not None:
        setup(monkeypatch, ours, stock)
    built = _count_tanh_normals(monkeypatch)
    td = TensorDict(observation=torch.rand(5, 3), batch_size=[5])
    a, b = _run(ours, td, mode), _run(stock, td, mode)
    assert len(built) == 2  # one distribution each: ours fell back to torchrl's path
    for key in ("action", "action_log_prob"):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape
        torch.testing.assert_close(a[key], b[key])


def test_global_hook_uses_torchrl(monkeypatch):
    _, (ours, _) = _pair(torch.zeros(2), torch.ones(2), *BOUNDS[0])
    built = _count_tanh_normals(monkeypatch)
    handle = _global_hook()
    try:
        _run(ours, TensorDict(observation=torch.zeros(2)), RANDOM)
    finally:
        handle.remove()
    assert built == [1]


def _non_contiguous(o):
    loc = (o * 0 + torch.arange(15.0).reshape(5, 3) / 7).t().contiguous().t()
    assert not loc.is_contiguous()
    return loc, o * 0 + 0.5


# name -> (_pair keyword arguments, observation): settings the direct path reproduces.
DIRECT = {
    "non-contiguous loc": ({"fn": _non_contiguous}, torch.zeros(5, 3)),
    "python float bounds": ({"dist_kwargs": {"low": -0.3, "high": 0.7}}, torch.zeros(5, 3)),
    "default bounds": ({"dist_kwargs": {}}, torch.zeros(5, 3)),
    "inference-mode bounds": (
        {"dist_kwargs": {"low": None, "high": None}},  # filled in by the test
        torch.zeros(5, 3),
    ),
    "TensorDictParams kwargs": (
        {
            "dist_kwargs": TensorDictParams(
                TensorDict(low=BOUNDS[2][0], high=BOUNDS[2][1]), no_convert=True
            )
        },
        torch.zeros(5, 3),
    ),
    "custom log_prob_key": ({"actor_kwargs": {"log_prob_key": "lp"}}, torch.zeros(5, 3)),
    "no log-prob": ({"actor_kwargs": {"return_log_prob": False}}, torch.zeros(5, 3)),
    "empty batch": ({}, torch.zeros(0, 3)),
}


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
@pytest.mark.parametrize("name", list(DIRECT))
def test_direct_path_settings_match_torchrl(monkeypatch, name, mode):
    kwargs, observation = DIRECT[name]
    if name == "inference-mode bounds":
        with torch.inference_mode():
            low, high = BOUNDS[2][0].clone(), BOUNDS[2][1].clone()
        kwargs = {"dist_kwargs": {"low": low, "high": high}}
    torch.manual_seed(4)
    loc, scale = torch.randn(5, 3), torch.rand(5, 3) + 0.1
    _, (ours, stock) = _pair(
        loc[: len(observation)], scale[: len(observation)], *BOUNDS[2], **kwargs
    )
    built = _count_tanh_normals(monkeypatch)
    td = TensorDict(observation=observation, batch_size=observation.shape[:1])
    for _ in range(2):  # the second call reads the cached bounds
        a = _run(ours, td, mode)
        assert built == []
        if name == "empty batch":  # torch's _sum_rightmost cannot reshape 0 elements
            assert a["action"].shape == (0, 3) and a["action_log_prob"].shape == (0,)
            continue
        b = _run(stock, td, mode)
        assert set(a.keys()) == set(b.keys())
        for key in b.keys():
            assert a[key].dtype == b[key].dtype
            torch.testing.assert_close(a[key], b[key])
        assert torch.equal(a["action"], b["action"])
        built.clear()


def test_replaced_float_bound_is_picked_up():
    # Python may give a new float the id of the one it replaces: the cache holds the object.
    _, (ours, _) = _pair(torch.zeros(1), torch.ones(1), -1.0, 1.0)
    kwargs = ours.module[-1].distribution_kwargs
    td = TensorDict(observation=torch.zeros(1))
    for high in (3.0, 5.0, 7.0, 9.0):
        kwargs["high"] = float(str(high))  # a fresh object each time
        assert _run(ours, td, DETERMINISTIC)["action"].item() == pytest.approx((high - 1.0) / 2)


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


@pytest.mark.parametrize("actor_index", [0, 1], ids=["ours", "torchrl"])
def test_bad_bounds_raise_like_torchrl(actor_index):
    _, actors = _pair(torch.zeros(1), torch.ones(1), torch.tensor(1.0), torch.tensor(1.0))
    with pytest.raises(RuntimeError, match="high values must be strictly greater"):
        _run(actors[actor_index], TensorDict(observation=torch.zeros(1)), RANDOM)


def _train_step_grads(actor, params, td, mode):
    out = _run(actor, td, mode)
    (out["action"].pow(2).sum() + out["action_log_prob"].sum()).backward()
    grads = (params.loc.grad.clone(), params.scale.grad.clone())
    params.zero_grad()
    return grads


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_training_after_inference_mode_collection(mode):
    # A cache filled under inference_mode (e.g. collection) must not hold inference tensors:
    # they cannot be saved for the backward of the next training call.
    torch.manual_seed(5)
    loc, scale = torch.randn(4, 3), torch.rand(4, 3) + 0.1
    grads = []
    for actor_index in (0, 1):
        params, actors = _pair(loc, scale, *BOUNDS[2])
        td = TensorDict(observation=torch.zeros(4, 3), batch_size=[4])
        with torch.inference_mode():
            _run(actors[actor_index], td, mode)
        grads.append(_train_step_grads(actors[actor_index], params, td, mode))
    for ours, reference in zip(*grads):
        torch.testing.assert_close(ours, reference)


def test_bound_changes_without_version_bump_are_picked_up():
    low, high = torch.tensor(-1.0), torch.tensor(1.0)
    _, (ours, stock) = _pair(torch.zeros(1), torch.ones(1), low, high)
    td = TensorDict(observation=torch.zeros(1))
    assert _run(ours, td, DETERMINISTIC)["action"].item() == 0.0
    high.data.fill_(3.0)  # .data writes do not move the version counter
    assert _run(ours, td, DETERMINISTIC)["action"].item() == 1.0
    high.data = torch.tensor(5.0)
    assert _run(ours, td, DETERMINISTIC)["action"].item() == 2.0
    assert _run(stock, td, DETERMINISTIC)["action"].item() == 2.0


def test_deepcopy_after_in_place_bound_change():
    # A deepcopy (a target network) restarts version counters: a bound cached at version 1
    # and then changed in place must not look unchanged in the copy.
    import copy

    _, (ours, _) = _pair(torch.zeros(1), torch.ones(1), torch.tensor(-1.0), torch.tensor(1.0))
    td = TensorDict(observation=torch.zeros(1))
    _run(ours, td, DETERMINISTIC)
    copied = copy.deepcopy(ours)
    copied.module[-1].distribution_kwargs["high"].fill_(3.0)
    assert _run(copied, td, DETERMINISTIC)["action"].item() == 1.0
    assert _run(ours, td, DETERMINISTIC)["action"].item() == 0.0


@pytest.mark.parametrize("bounds", BOUNDS[1:], ids=["exact in float16", "inexact"])
@pytest.mark.parametrize("convert", ["double", "half"])
def test_dtype_conversion_of_the_actor(convert, bounds):
    # TensorDictParams bounds are converted with the module, in place of the same object.
    torch.manual_seed(6)
    kwargs = TensorDictParams(
        TensorDict(low=bounds[0].clone(), high=bounds[1].clone()), no_convert=True
    )
    _, (ours, stock) = _pair(torch.randn(3), torch.rand(3) + 0.1, None, None, dist_kwargs=kwargs)
    td = TensorDict(observation=torch.zeros(3))
    _run(ours, td, DETERMINISTIC)  # fills the cache in float32
    ours, stock = getattr(ours, convert)(), getattr(stock, convert)()
    dtype = torch.float64 if convert == "double" else torch.float16
    assert ours.module[-1].distribution_kwargs["low"].dtype == dtype
    td = TensorDict(observation=torch.zeros(3, dtype=dtype))
    for mode in (RANDOM, DETERMINISTIC):
        a, b = _run(ours, td, mode), _run(stock, td, mode)
        assert a["action"].dtype == b["action"].dtype == dtype
        assert torch.equal(a["action"], b["action"])
        assert a["action_log_prob"].dtype == b["action_log_prob"].dtype
        tolerance = {"atol": 1e-2, "rtol": 1e-2} if convert == "half" else {}  # a float16 ulp
        torch.testing.assert_close(a["action_log_prob"], b["action_log_prob"], **tolerance)


@pytest.mark.parametrize("mode", [RANDOM, DETERMINISTIC], ids=str)
def test_compiles_to_one_graph(mode):
    # Traced by torch.compile, the actor takes torchrl's path (which traces without a break).
    from torchrl_options.modules import make_intra_option_actor

    actor = make_intra_option_actor(5, Bounded(-1.0, 1.0, shape=(2,)), 4, num_cells=16)
    td = TensorDict(observation=torch.randn(3, 5), option=torch.tensor([0, 1, 2]), batch_size=[3])
    torch._dynamo.reset()
    compiled = torch.compile(actor, fullgraph=True, backend="eager")
    with set_exploration_type(mode), torch.no_grad():
        torch.manual_seed(0)
        out = compiled(td.clone())
        torch.manual_seed(0)
        eager = actor(td.clone())
    assert torch.equal(out["action"], eager["action"])
    torch.testing.assert_close(out["action_log_prob"], eager["action_log_prob"])
