"""The composed option policy in a real TorchRL Collector over dm_control (issue 3 "must show").

Real physics (DMControlEnv cartpole/balance), real SerialEnv of 2, real Collector. Heads are
"forced" by setting their real parameters (zero weights, chosen biases) so that beta is
exactly 0 or 1 and each option maps to a distinguishable action; nothing is mocked.
"""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_options.envs import make_option_env
from torchrl_options.modules import (
    OptionSelector,
    make_intra_option_actor,
    make_option_agent,
    make_option_policy,
    make_option_value_critic,
    make_termination_head,
)

N_OPTIONS = 4
MAX_STEPS = 5  # short episodes: 24 steps per env give 4+ episodes per env
LOCS = torch.tensor([-1.5, -0.5, 0.5, 1.5])  # pre-tanh action mean of each option


@pytest.fixture(autouse=True)
def _one_thread():
    # Closing a SerialEnv raises torch's thread count by its number of workers
    # (torchrl BatchedEnvBase.close); keep the suite at one thread per process.
    yield
    torch.set_num_threads(1)


def _env():
    return make_option_env(
        SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")), N_OPTIONS, max_steps=MAX_STEPS
    )


def _force_head(head, bias: torch.Tensor) -> None:
    """Make an "mlp" head output exactly ``bias`` whatever the input."""
    with torch.no_grad():
        for p in head.parameters():
            p.zero_()
        head.module.backbone[-1].bias.copy_(bias)


def _policy(env, *, beta: float, eps: float, actor_backbone: str = "per_option", q_bias=None):
    obs, act = env.observation_spec["observation"], env.action_spec
    actor = make_intra_option_actor(
        obs, act, N_OPTIONS, backbone=actor_backbone, num_cells=16, num_experts=8
    )
    if actor_backbone == "per_option":
        # Option w acts with mean tanh(LOCS[w]) and a tiny scale: the action identifies the option.
        net = actor.module[0].module.backbone
        with torch.no_grad():
            for p in net.parameters():
                p.zero_()
            net.biases[-1][:, 0] = LOCS
            net.biases[-1][:, 1] = -30.0  # scale -> scale_lb = 1e-4
    termination = make_termination_head(obs, N_OPTIONS, num_cells=8)
    _force_head(termination, torch.full((N_OPTIONS,), 1e4 if beta == 1.0 else -1e4))
    option_value = make_option_value_critic(obs, N_OPTIONS, num_cells=8)
    if q_bias is not None:
        _force_head(option_value, q_bias)
    selector = OptionSelector(N_OPTIONS, eps_init=eps, eps_end=eps)
    return make_option_policy(actor, termination, option_value, selector, env=env)


def _collect(env, policy, frames=48, exploration=ExplorationType.RANDOM):
    collector = Collector(
        env, policy, frames_per_batch=frames, total_frames=frames, exploration_type=exploration
    )
    data = next(iter(collector))
    assert "option" in collector._policy_output_keys  # the policy spec makes option a policy output
    collector.shutdown()
    return data


def _segments(data):
    """Yield (env, start, stop) of every episode piece in a [n_envs, T] collector batch."""
    is_init = data["is_init"].squeeze(-1)
    for e in range(is_init.shape[0]):
        starts = is_init[e].nonzero().squeeze(-1).tolist()
        bounds = [0, *[s for s in starts if s > 0], is_init.shape[1]]
        for a, b in zip(bounds[:-1], bounds[1:]):
            yield e, a, b


def test_beta_zero_option_constant_within_episode_and_reselected_at_reset():
    env = _env()
    data = _collect(env, _policy(env, beta=0.0, eps=1.0))
    assert data.batch_size == (2, 24)
    assert int(data["is_init"].sum()) >= 8  # 2 envs x 4+ episodes
    option = data["option"]
    for e, a, b in _segments(data):
        assert (option[e, a:b] == option[e, a]).all(), (
            f"option changed inside an episode: {option[e, a:b]}"
        )
    assert not data["option_terminated"].any()
    # Re-selection at reset: the primer resets the option to 0, a uniform draw (eps=1) over
    # 8+ episodes must produce other options too.
    assert len(set(option[data["is_init"].squeeze(-1)].tolist())) > 1


def test_reset_selects_greedy_option_not_primer_default():
    env = _env()
    data = _collect(env, _policy(env, beta=0.0, eps=0.0, q_bias=torch.tensor([0.0, 0.0, 0.0, 1.0])))
    assert (
        data["option"] == 3
    ).all()  # primer resets to 0; the selector must replace it at is_init


def test_beta_one_option_reselected_every_step():
    env = _env()
    data = _collect(env, _policy(env, beta=1.0, eps=1.0))
    is_init = data["is_init"].squeeze(-1)
    assert data["option_terminated"][~is_init].all()
    assert not data["option_terminated"][is_init].any()
    option = data["option"]
    changed = (option[:, 1:] != option[:, :-1]).float().mean()
    assert changed > 0.5  # uniform re-draw every step changes the option 3/4 of the time


def test_every_transition_carries_the_option_that_produced_its_action():
    env = _env()
    data = _collect(env, _policy(env, beta=1.0, eps=1.0))
    action = data["action"].squeeze(-1)
    decoded = (action.unsqueeze(-1) - torch.tanh(LOCS)).abs().argmin(-1)
    assert (decoded == data["option"]).all()
    # next["option"] is what the next step reads as the previous option
    assert (data["next", "option"] == data["option"]).all()
    assert len(set(data["option"].flatten().tolist())) == N_OPTIONS


def test_moe_actor_log_prob_recomputed_from_stored_option_matches():
    env = _env()
    policy = _policy(env, beta=1.0, eps=1.0, actor_backbone="moe").eval()  # clean gates
    with torch.no_grad():  # gates start at zero (uniform routing): make the options differ
        policy.actor.module[0].module.backbone.moe.gate.weight.normal_()
    data = _collect(env, policy, frames=24).reshape(-1)
    actor = policy.actor
    td = data.select("observation", "option").clone()
    log_prob = actor.get_dist(td).log_prob(data["action"])
    torch.testing.assert_close(log_prob, data["action_log_prob"], rtol=1e-4, atol=1e-4)
    td["option"] = (data["option"] + 1) % N_OPTIONS
    shifted = actor.get_dist(td).log_prob(data["action"])
    assert (shifted - data["action_log_prob"]).abs().max() > 1e-2


def test_deterministic_mode_greedy_option_and_mean_action():
    env = _env()
    q_bias = torch.tensor([0.0, 2.0, 0.0, 0.0])
    policy = _policy(env, beta=1.0, eps=1.0, q_bias=q_bias)
    data = _collect(env, policy, frames=12, exploration=ExplorationType.DETERMINISTIC)
    assert (data["option"] == 1).all()  # greedy despite eps = 1
    torch.testing.assert_close(data["action"].squeeze(-1), torch.tanh(LOCS[1]).expand(2, 6))
    is_init = data["is_init"].squeeze(-1)
    assert data["option_terminated"][~is_init].all()  # beta = 1 > 0.5


def test_deterministic_mode_keeps_option_when_beta_below_half():
    env = _env()
    policy = _policy(env, beta=0.0, eps=1.0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        td["option"] = torch.tensor([2, 0])
        td["is_init"] = torch.zeros(2, 1, dtype=torch.bool)
        out = policy(td)
    assert out["option"].tolist() == [2, 0]


def test_make_option_agent_collects_with_moe_actor():
    env = _env()
    agent = make_option_agent(
        env.observation_spec["observation"], env.action_spec, N_OPTIONS, num_cells=16, env=env
    )
    data = _collect(env, agent.policy, frames=12)
    keys = {"option", "option_terminated", "termination_prob", "option_value", "action_log_prob"}
    assert keys <= set(data.keys())
    assert data["termination_prob"].shape == (2, 6, N_OPTIONS)
    assert agent.intra_option_critic(data)["intra_option_value"].shape == (2, 6, N_OPTIONS)


def test_mismatched_env_specs_raise_clear_errors():
    env = _env()
    obs, act = env.observation_spec["observation"], env.action_spec
    parts = dict(
        actor=make_intra_option_actor(obs, act, N_OPTIONS, num_cells=8),
        termination=make_termination_head(obs, N_OPTIONS, num_cells=8),
        option_value=make_option_value_critic(obs, N_OPTIONS, num_cells=8),
    )
    with pytest.raises(
        ValueError, match="option primer has 4 options but the policy has num_options=3"
    ):
        make_option_agent(obs, act, 3, num_cells=8, env=env)
    with pytest.raises(
        ValueError, match="observation width 5 does not match the actor's observation_dim=7"
    ):
        make_option_agent(7, act, N_OPTIONS, num_cells=8, env=env)
    three = make_termination_head(obs, 3, num_cells=8)
    with pytest.raises(
        ValueError, match="termination has num_options=3 but the selector has num_options=4"
    ):
        make_option_policy(parts["actor"], three, parts["option_value"], OptionSelector(N_OPTIONS))
    bad = make_termination_head(obs, N_OPTIONS, num_cells=8, termination_key="beta")
    with pytest.raises(ValueError, match="selector reads 'termination_prob'"):
        make_option_policy(parts["actor"], bad, parts["option_value"], OptionSelector(N_OPTIONS))
    bare = DMControlEnv("cartpole", "balance")
    with pytest.raises(ValueError, match="make_option_primer"):
        make_option_policy(**parts, selector=OptionSelector(N_OPTIONS), env=bare)


def test_collector_auto_registers_init_tracker_and_option_primer():
    base = TransformedEnv(
        SerialEnv(2, lambda: DMControlEnv("cartpole", "balance")),
        Compose(
            CatTensors(in_keys=["position", "velocity"], out_key="observation"),
            DoubleToFloat(),
            StepCounter(max_steps=MAX_STEPS),
        ),
    )
    agent = make_option_agent(
        base.observation_spec["observation"], base.action_spec, N_OPTIONS, num_cells=8
    )
    collector = Collector(
        base,
        agent.policy,
        frames_per_batch=12,
        total_frames=12,
        auto_register_policy_transforms=True,
    )
    data = next(iter(collector))
    collector.shutdown()
    assert data["option"].shape == (2, 6) and data["is_init"][:, 0].all()
    assert (data["next", "option"] == data["option"]).all()


def test_compiled_policy_matches_eager_and_follows_the_exploration_mode():
    # torch.compile's guards must see the exploration type that the selector and the actor
    # read in Python: alternating RANDOM and DETERMINISTIC calls on one compiled policy give
    # the eager outputs (actions bit for bit: the direct TanhNormal path draws like torchrl's). backend="eager" checks dynamo's capture and guards without a C++
    # toolchain; its random ops draw from the same generator as eager mode.
    from tensordict import TensorDict
    from torchrl.data import Bounded

    agent = make_option_agent(5, Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=32)
    agent.policy.eval()
    compiled = torch.compile(agent.policy, backend="eager")
    td = TensorDict(
        observation=torch.randn(3, 5),
        option=torch.tensor([0, 1, 2]),
        is_init=torch.tensor([[True], [False], [False]]),
        batch_size=[3],
    )
    actions = {}
    with torch.no_grad():
        for mode in [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC] * 2:
            with set_exploration_type(mode):
                torch.manual_seed(0)
                eager = agent.policy(td.clone())
                torch.manual_seed(0)
                out = compiled(td.clone())
            for key in ("option", "option_terminated", "action"):
                assert torch.equal(out[key], eager[key]), (mode, key)
            # compiled, the actor takes torchrl's TanhNormal path: the same value to rounding
            torch.testing.assert_close(out["action_log_prob"], eager["action_log_prob"])
            actions[mode] = out["action"]
    assert not torch.equal(actions[ExplorationType.RANDOM], actions[ExplorationType.DETERMINISTIC])
