"""The continual protocol of recipes/continual_soc.py (``continual.*``, issue 14 §0): what the
replay holds after a task change for fine-tuning, perfect memory and the reservoir baseline,
optimizer and entropy-coefficient resets, the named sequences, the method labels of results.json,
and the per-task diagnostics. Real dm_control, real TorchRL collectors and replay buffers."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tests.recipes.test_continual_soc import TINY, _compose
from torchrl_options.checkpoint import load_checkpoint
from torchrl_options.objectives import ForeachSoftUpdate

FRAMES_PER_TASK = 100  # TINY_BUDGET's


def _run(recipe, tmp_path, overrides):
    run_dir = tmp_path / "run"
    cfg = _compose([*TINY, "logger.backend=none", f"run_dir={run_dir}", *overrides])
    return cfg, run_dir, recipe.train(cfg, run_dir)


def _replayed_modes(utils, cfg, run_dir) -> torch.Tensor:
    """The ``mode`` of every transition in the final checkpoint's replay memory."""
    buffer = utils.make_replay_buffer(cfg)
    utils.load_replay_buffer_state(buffer, load_checkpoint(run_dir / "checkpoint.pt")["buffer"])
    return buffer[: len(buffer)]["mode"].reshape(-1)


@pytest.mark.parametrize(
    "replay, expected",
    [
        # fine-tuning: the replay is emptied at the task change, only the last task remains
        ("fine_tuning", {1: FRAMES_PER_TASK}),
        # perfect memory: every transition of the stream
        ("perfect_memory", {0: FRAMES_PER_TASK, 1: FRAMES_PER_TASK}),
    ],
)
def test_replay_after_the_task_change(recipe, utils, tmp_path, replay, expected):
    cfg, run_dir, results = _run(recipe, tmp_path, ["algo=sac", f"continual.replay={replay}"])
    modes = _replayed_modes(utils, cfg, run_dir)
    assert {int(m): int((modes == m).sum()) for m in modes.unique()} == expected
    assert results["continual"]["replay"] == replay
    assert results["continual"]["memory_size"] == sum(expected.values())
    assert results["continual"]["memory_fraction"] == sum(expected.values()) / 200
    assert results["method"] == ("sac" if replay == "fine_tuning" else "sac+perfect_memory")


@pytest.mark.parametrize("algo", ["sac", "sac_mer"])
def test_reservoir_holds_a_bounded_sample_of_every_task(recipe, utils, tmp_path, algo):
    cfg, run_dir, results = _run(
        recipe,
        tmp_path,
        [f"algo={algo}", "continual.replay=reservoir", "continual.memory_size=60"],
    )
    modes = _replayed_modes(utils, cfg, run_dir)
    assert modes.numel() == 60
    # a uniform sample of 200 frames, 100 per task: both tasks are there
    assert set(modes.tolist()) == {0, 1}
    assert results["continual"] == {
        "replay": "reservoir",
        "memory_size": 60,
        "memory_fraction": 0.3,
        "reset_optimizer": False,
        "reset_alpha": False,
        "reset_exploration": False,
    }
    # reservoir is sac_mer's own protocol (no suffix), the reservoir baseline for sac
    assert results["method"] == {"sac": "sac+reservoir", "sac_mer": "sac_mer"}[algo]


def test_task_change_resets_the_optimizer_and_alpha_when_asked(
    recipe, utils, tmp_path, monkeypatch
):
    """At the task change the optimizer state is cleared and log(alpha) set back to
    log(alpha_init); without the keys neither happens."""
    cleared = []  # optimizer state sizes just before each reset
    original = utils.PlainUpdater.reset_optimizer

    def spy(self):
        cleared.append(len(self.optimizer.state))
        original(self)

    monkeypatch.setattr(utils.PlainUpdater, "reset_optimizer", spy)
    base = [*TINY, "algo=sac", "loss.alpha_init=0.5", "logger.backend=none"]
    log_alpha = {}
    for name, keys in (
        ("reset", ["continual.reset_optimizer=true", "continual.reset_alpha=true"]),
        ("keep", []),
    ):
        run_dir = tmp_path / name
        results = recipe.train(_compose([*base, *keys, f"run_dir={run_dir}"]), run_dir)
        log_alpha[name] = float(load_checkpoint(run_dir / "checkpoint.pt")["loss"]["log_alpha"])
        if name == "reset":
            assert cleared and cleared[0] > 0  # once, and Adam had moments to forget
            assert results["method"] == "sac+reset_optimizer+reset_alpha"
    assert len(cleared) == 1  # not without the key
    # reset: alpha trained on the last task only, so it is nearer its start than when kept
    start = math.log(0.5)
    assert abs(log_alpha["reset"] - start) < abs(log_alpha["keep"] - start)


def _selector_eps(run_dir) -> float:
    policy = load_checkpoint(run_dir / "checkpoint.pt")["policy"]
    (key,) = [k for k in policy if k.split(".")[-1] == "eps"]  # the live buffer, not eps_init
    return float(policy[key])


def test_task_change_resets_the_option_epsilon_when_asked(recipe, tmp_path):
    """eps anneals 0.5 -> 0.05 over 150 frames: kept, it is at eps_end after the 200-frame stream;
    reset at the task change (frame 100), it restarts from 0.5 and is 0.5 - 100 * 0.003 = 0.2."""
    base = [
        *TINY,
        "algo=soc",
        "logger.backend=none",
        "exploration.eps_init=0.5",
        "exploration.eps_end=0.05",
        "exploration.annealing_num_steps=150",
    ]
    eps = {}
    for name, keys in (("reset", ["continual.reset_exploration=true"]), ("keep", [])):
        run_dir = tmp_path / name
        results = recipe.train(_compose([*base, *keys, f"run_dir={run_dir}"]), run_dir)
        eps[name] = _selector_eps(run_dir)
        assert results["continual"]["reset_exploration"] is (name == "reset")
        assert results["method"] == {"reset": "soc+reset_exploration", "keep": "soc"}[name]
    assert eps["keep"] == pytest.approx(0.05)
    assert eps["reset"] == pytest.approx(0.2)


def test_optimizer_reset_clears_adam_state(utils):
    cfg = _compose([*TINY, "algo=sac"])
    from torchrl_options.envs import make_hidden_mode_env

    env = make_hidden_mode_env(["cartpole-balance"], seed=0)
    agent = utils.make_agent(cfg, env)
    target = utils.make_target_updater(cfg, agent.loss)
    updater = utils.make_updater(cfg, agent.loss, utils.make_replay_buffer(cfg), target)
    with torch.no_grad():
        batch = env.rollout(40, agent.policy)
    assert len(list(updater.updates(batch.reshape(-1)[:32], 1))) == 1
    assert len(updater.optimizer.state) > 0
    before = [p.detach().clone() for p in updater.params]
    updater.reset_optimizer()
    assert len(updater.optimizer.state) == 0
    assert all(torch.equal(a, p) for a, p in zip(before, updater.params))  # parameters kept
    assert len(list(updater.updates(batch.reshape(-1)[:32], 1))) == 1  # starts again
    env.close()


@pytest.mark.parametrize("algo", ["sac", "soc_moe_mer"])
def test_foreach_adam_and_soft_update_train_bit_for_bit_as_the_stock_ones(utils, algo):
    # The recipe asks for foreach Adam (on a CPU torch's default loops over the tensors in
    # Python) and moves its targets with ForeachSoftUpdate; the README's seeded tables rely on
    # neither changing a value: parameters and targets equal those of torch's default Adam and
    # TorchRL's SoftUpdate.
    cfg = _compose([*TINY, f"algo={algo}"])
    env = utils.make_env(cfg, seed=0)
    with torch.no_grad():
        policy = make_agent_for(utils, cfg, env).policy
        batch = env.rollout(60, policy, break_when_any_done=False).reshape(-1)
    states = {}
    for recipe in (True, False):
        agent = make_agent_for(utils, cfg, env)
        target = utils.make_target_updater(cfg, agent.loss)
        assert isinstance(target, ForeachSoftUpdate)  # what the recipe builds
        if not recipe:
            target = SoftUpdate(agent.loss, tau=float(cfg.loss.tau))
        updater = utils.make_updater(cfg, agent.loss, utils.make_replay_buffer(cfg), target)
        assert updater.optimizer.defaults["foreach"] is True  # what the recipe builds
        if not recipe:  # torch's default on a CPU, over the same tensors
            default = torch.optim.Adam(updater.optimizer.param_groups[0]["params"], lr=cfg.optim.lr)
            assert default.defaults["foreach"] is None
            if hasattr(updater, "mer"):
                updater.mer.meta_optimizer = default
            else:
                updater.optimizer = updater.step.optimizer = default
        torch.manual_seed(1)
        for _ in range(2):  # Adam's moments are not zero at the second step
            assert len(list(updater.updates(batch[:48], 3))) == 3
        states[recipe] = {k: v.clone() for k, v in agent.loss.state_dict().items()}
    env.close()
    # the target networks are compared too (not only e.g. SACLoss's target_entropy buffer)
    assert any(key.startswith("target_") and "_params." in key for key in states[True])
    assert all(torch.equal(value, states[False][key]) for key, value in states[True].items())


def make_agent_for(utils, cfg, env):
    torch.manual_seed(0)
    return utils.make_agent(cfg, env)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["continual.replay=forever"], "continual.replay must be one of auto, fine_tuning"),
        (["algo=sac_mer", "continual.replay=fine_tuning"], "replays memories of past tasks"),
        (
            ["algo=sac", "continual.replay=perfect_memory", "optim.buffer_size=150"],
            "optim.buffer_size=150 is smaller; raise it to >= 200",
        ),
        (["continual.memory_size=0"], "continual.memory_size must be a positive integer"),
        (["continual.reset_alpha=maybe"], "continual.reset_alpha must be true or false"),
        (
            ["algo=sac", "continual.reset_exploration=true"],
            "which algo=sac does not have: use it with soc, soc_moe or soc_moe_mer",
        ),
    ],
)
def test_bad_protocol_keys_are_config_errors(schema, overrides, message):
    with pytest.raises(schema.ConfigError, match=message):
        schema.validate_config(_compose([*TINY, *overrides]))


@pytest.mark.parametrize(
    "sequence, names, stream",
    [
        ("default", ["cartpole-balance", "cartpole-balance_sparse", "cartpole-swingup"], 24_000),
        ("reversed_actuator", ["cartpole-balance", "cartpole-balance_reversed"], 24_000),
        ("left_right", ["cartpole-park_left", "cartpole-park_right"], 40_000),
        ("reach_left_right", ["point_mass-reach_left", "point_mass-reach_right"], 24_000),
        ("balance_hang", ["cartpole-balance", "cartpole-hang"], 24_000),
    ],
)
def test_sequences_name_their_tasks_and_stream_length(utils, schema, sequence, names, stream):
    cfg = _compose([f"sequence={sequence}"])
    schema.validate_config(cfg)
    assert utils.task_names(cfg) == names
    assert utils.sequence_name(cfg) == sequence
    assert schema.stream_frames(cfg) == stream  # every method of a sequence gets this budget
    # tasks overridden on the command line are not that sequence any more
    custom = _compose([f"sequence={sequence}", "env.tasks=[cartpole-swingup]"])
    assert utils.sequence_name(custom) == "custom:cartpole-swingup"


def test_conflicting_reward_modes_pay_nothing_on_the_wrong_side():
    """park_left and park_right: a cart parked at x = +0.5 earns (almost) no park_left reward."""
    from torchrl_options.envs.reward_modes import REWARD_MODES

    class Physics:  # the cartpole physics accessors the reward reads, at a chosen state
        def __init__(self, x):
            self.x = x

        def pole_angle_cosine(self):
            return torch.ones(1).numpy()

        def cart_position(self):
            return self.x

        def control(self):
            return torch.zeros(1).numpy()

        def angular_vel(self):
            return torch.zeros(1).numpy()

    left = REWARD_MODES["cartpole"]["park_left"].function
    right = REWARD_MODES["cartpole"]["park_right"].function
    assert left(Physics(-0.5)) == pytest.approx(1.0) and right(Physics(0.5)) == pytest.approx(1.0)
    assert left(Physics(-0.3)) == pytest.approx(1.0)  # inside the +-0.25 band
    # gaussian tolerance, 0.1 at the margin (0.5) beyond the band: 0.1 ** (d / 0.5) ** 2
    assert left(Physics(0.5)) == pytest.approx(0.1 ** (0.75 / 0.5) ** 2)  # 0.006: wrong side
    assert right(Physics(-0.5)) == pytest.approx(0.1 ** (0.75 / 0.5) ** 2)
    assert left(Physics(0.0)) == pytest.approx(0.1 ** (0.25 / 0.5) ** 2)  # 0.56 at the start


def test_diagnostics_reach_results_and_the_checkpoint(recipe, tmp_path):
    from torchrl_options.evaluation import ContinualDiagnostics

    run_dir = tmp_path / "run"
    overrides = [*TINY, "algo=soc_moe_mer", "logger.backend=none", f"run_dir={run_dir}"]
    results = recipe.train(_compose(overrides), run_dir)
    diagnostics = results["diagnostics"]
    counts = diagnostics["option_usage"]["counts"]
    assert [sum(row) for row in counts] == [FRAMES_PER_TASK, FRAMES_PER_TASK]
    (layer,) = diagnostics["expert_usage"].values()
    assert len(layer["usage"]) == 2  # one [gates, experts] table per task
    assert diagnostics["grad_cosine"]["num_points"] > 0
    for png in ("option_usage.png", "expert_usage_by_task.png", "grad_cosine.png"):
        assert png in results["plots"] and (run_dir / png).stat().st_size > 0
    # the checkpoint holds the same diagnostics (what a resumed run continues from)
    restored = ContinualDiagnostics(results["tasks"], 2, task_boundaries=[FRAMES_PER_TASK])
    restored.load_state_dict(load_checkpoint(run_dir / "checkpoint.pt")["diagnostics"])
    assert restored.to_dict() == diagnostics


@pytest.mark.parametrize(
    "label",
    [
        "sac",
        "sac+perfect_memory",
        "sac+reservoir",
        "sac+oracle",
        "sac+perfect_memory+oracle",
        "sac_mer",
        "soc_moe_mer",
        "soc_moe_mer+modular",
        "sac+reset_optimizer+reset_alpha",
        "sac_mer+context",
        "soc_moe_mer+context",
        "soc_moe_mer+context+reset_exploration",
        "soc_moe_mer+context+state_only_actor",
        "sac+context+state_only_actor",
    ],
)
def test_sweep_method_labels_round_trip_through_the_recipe(utils, schema, label, monkeypatch):
    """benchmarks/continual_sweep.py's run folder names are the ``method`` results.json gives."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "continual_sweep.py"
    monkeypatch.syspath_prepend(str(path.parent))  # as running the script does: its _common
    spec = importlib.util.spec_from_file_location("continual_sweep", path)
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    cfg = _compose(sweep.method_overrides(label))
    schema.validate_config(cfg)
    assert utils.method_label(cfg) == label


@pytest.mark.parametrize("algo", ["sac", "sac_mer"])
def test_updaters_write_the_collected_batch_once_and_wait_for_one_batch(utils, algo):
    """Both updaters own when the collected rows enter their buffer (plain: before its
    updates; MER: after them, Riemer et al. Algorithm 1) and update only once the memory and
    the collected rows hold one ``optim.batch_size`` (32 in TINY)."""
    from torchrl_options.envs import make_hidden_mode_env

    cfg = _compose([*TINY, f"algo={algo}"])
    env = make_hidden_mode_env(["cartpole-balance"], seed=0)
    agent = utils.make_agent(cfg, env)
    buffer = utils.make_replay_buffer(cfg)
    updater = utils.make_updater(
        cfg, agent.loss, buffer, utils.make_target_updater(cfg, agent.loss)
    )
    with torch.no_grad():
        rows = env.rollout(40, agent.policy).reshape(-1)
    env.close()
    assert list(updater.updates(rows[:10], 3)) == [] and len(buffer) == 10  # under one batch
    sizes = []
    for _ in updater.updates(rows[10:40], 3):
        sizes.append(len(buffer))
    assert len(sizes) == 3 and len(buffer) == 40
    assert sizes == ([40] * 3 if algo == "sac" else [10] * 3)  # MER writes after its updates


def test_transition_context_reaches_the_replay_and_the_method_label(recipe, utils, tmp_path):
    """``env.transition_context=true`` (issue 14 §4): every replayed observation carries the
    previous observation, action and reward (cartpole: 5 + 5 + 1 + 1 features), the learner
    trains on them end to end, and the run is labelled ``+context``."""
    cfg, run_dir, results = _run(
        recipe,
        tmp_path,
        ["algo=soc_moe_mer", "env.transition_context=true"],
    )
    buffer = utils.make_replay_buffer(cfg)
    utils.load_replay_buffer_state(buffer, load_checkpoint(run_dir / "checkpoint.pt")["buffer"])
    replayed = buffer[: len(buffer)]
    assert replayed["observation"].shape[-1] == 12
    # the carried previous observation is the step's own observation one step earlier
    assert torch.equal(replayed["next", "observation"][..., 5:10], replayed["observation"][..., :5])
    assert results["method"] == "soc_moe_mer+context"
    assert math.isfinite(results["metrics"]["average_performance"])


def _actor_action(agent, observation: torch.Tensor, option_algo: bool) -> torch.Tensor:
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict(observation=observation, batch_size=observation.shape[:1])
    if option_algo:
        td["option"] = torch.zeros(observation.shape[0], dtype=torch.long)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return agent.loss.actor_network(td)["action"]


@pytest.mark.parametrize("algo", ["sac", "soc_moe_mer"])
def test_state_only_actor_ignores_the_context_the_critics_read(utils, algo):
    """``model.actor_reads_context=false`` (issue 14 §4, the third change): the actor reads the
    5 state features of cartpole, the critics (and, for option algos, the option level) all 12."""
    cfg = _compose(
        [*TINY, f"algo={algo}", "env.transition_context=true", "model.actor_reads_context=false"]
    )
    env = utils.make_env(cfg, seed=0)
    agent = utils.make_agent(cfg, env)
    env.close()
    agent.networks["actor"].eval()  # no gate noise
    torch.manual_seed(0)
    observation = torch.randn(6, 12)
    new_context = observation.clone()
    new_context[:, 5:] = torch.randn(6, 7)
    new_state = observation.clone()
    new_state[:, :5] += 1.0
    option_algo = algo != "sac"
    action = _actor_action(agent, observation, option_algo)
    assert torch.equal(_actor_action(agent, new_context, option_algo), action)
    assert not torch.allclose(_actor_action(agent, new_state, option_algo), action)
    # the critic reads the whole observation (sac's Q-value the action too)
    critic, width = (
        (agent.loss.qvalue_network, 12 + 1)
        if algo == "sac"
        else (agent.networks["option_value"], 12)
    )
    first = next(p for p in critic.parameters() if p.dim() >= 2)
    assert first.shape[-1] == width
    assert utils.method_label(cfg) == f"{algo}+context+state_only_actor"


def test_state_only_actor_trains_end_to_end(recipe, tmp_path):
    cfg, _, results = _run(
        recipe,
        tmp_path,
        ["algo=soc_moe_mer", "env.transition_context=true", "model.actor_reads_context=false"],
    )
    assert results["method"] == "soc_moe_mer+context+state_only_actor"
    assert math.isfinite(results["metrics"]["average_performance"])


def test_end_to_end_benchmark_times_warm_up_from_results_json(monkeypatch):
    """benchmarks/end_to_end.py's after-warm-up time: the training-loop seconds between the
    first evaluation at or after ``--warm-frames`` and the last one (results.json's
    ``eval_wall_s``, written by the recipe)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "end_to_end.py"
    monkeypatch.syspath_prepend(str(path.parent))
    spec = importlib.util.spec_from_file_location("end_to_end", path)
    end_to_end = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(end_to_end)
    times = [[0, 0.0], [2000, 30.0], [4000, 55.5], [6000, 80.0], [8000, 101.5]]
    assert end_to_end.after_warm_up(times, 3000) == (4000, 8000, 46.0)
    with pytest.raises(SystemExit, match="fewer than two evaluations after frame 8000"):
        end_to_end.after_warm_up(times, 8000)
