"""The recipe's config schema (``recipes/continual_soc_schema.py``) and ``validate_config``: every
bad config is refused before training with one message naming the key and its accepted values,
and on the command line with one ``error:`` line and exit code 2 (issue 15, item 3)."""

from __future__ import annotations

import json

import pytest
import torch

from tests.recipes.conftest import _from_recipes
from tests.recipes.test_continual_soc import SCRIPT, _compose

RECIPES_CONFIG = SCRIPT.parent / "config"


@pytest.fixture(scope="module")
def config():
    """``(continual_soc_schema, continual_soc_utils)``."""
    yield from _from_recipes("continual_soc_schema", "continual_soc_utils")


def _refused(config, overrides: list[str]) -> str:
    """The one-line message ``validate_config`` refuses ``overrides`` with."""
    schema, utils = config
    assert utils.ConfigError is schema.ConfigError  # one error class, importable from both
    with pytest.raises(schema.ConfigError) as info:
        schema.validate_config(_compose(overrides))
    message = str(info.value)
    assert "\n" not in message, message
    return message


# (override, what the message must hold: the key and its accepted values) — the issue's list
ISSUE_CASES = [
    (["seed=abc"], "seed must be an integer in [0, 2147483647], got 'abc'"),
    (["num_threads=0"], "num_threads must be a positive integer, got 0"),
    (["optim.lr=-1"], "optim.lr must be a finite number > 0, got -1"),
    (["loss.tau=2"], "loss.tau must be in (0, 1], got 2"),
    (["loss.alpha_init=-1"], "loss.alpha_init must be a finite number > 0, got -1"),
    (["mer.inner_lr=-1"], "mer.inner_lr must be a finite number > 0, got -1"),
    (["optim.max_grad_norm=-1"], "optim.max_grad_norm must be a finite number > 0, got -1"),
    (["exploration.annealing_num_steps=-5"], "exploration.annealing_num_steps must be a positive"),
    (
        ["env.tasks=[cartpole-balance,walker-walk]"],
        "env.tasks must all be tasks of one dm_control domain (one env, one observation and "
        "action space), got the domains ['cartpole', 'walker']",
    ),
    (["loss.gamma=1.5"], "loss.gamma must be in [0, 1], got 1.5"),
    (["loss.termination_reg=-1"], "loss.termination_reg must be a finite number >= 0, got -1"),
    (
        ["continual.memory_size=100"],  # soc_moe_mer: its reservoir
        "continual.memory_size=100 must be >= optim.batch_size=128",
    ),
    (
        ["algo=sac", "continual.replay=reservoir", "continual.memory_size=100"],
        "continual.memory_size=100 must be >= optim.batch_size=128",
    ),
    (["optim.init_random_frames=-100"], "optim.init_random_frames must be an integer >= 0"),
    (
        ["+env.frames_per_tasks=99"],
        "unknown key env.frames_per_tasks (did you mean env.frames_per_task?); env accepts: "
        "sequence, tasks, frames_per_task,",
    ),
    (
        ["env.tasks=cartpole-balance"],
        "env.tasks must be a list of tasks, e.g. [cartpole-balance], got 'cartpole-balance'",
    ),
    (["loss.balancing_coef=nan"], "loss.balancing_coef must be a finite number >= 0, got nan"),
]


@pytest.mark.parametrize(
    "overrides, message", ISSUE_CASES, ids=[" ".join(case[0]) for case in ISSUE_CASES]
)
def test_each_bad_config_of_the_issue_is_refused_naming_the_key_and_accepted_values(
    config, overrides, message
):
    assert message in _refused(config, overrides)


MORE_CASES = [
    (["optim.lr=inf"], "optim.lr must be a finite number > 0, got inf"),
    (["seed=-1"], "seed must be an integer in [0, 2147483647], got -1"),
    (["env.frame_skip=1.5"], "env.frame_skip must be a positive integer, got 1.5"),
    (["optim.batch_size=true"], "optim.batch_size must be a positive integer, got True"),
    (["exploration.eps_end=-0.1"], "exploration.eps_end must be in [0, 1], got -0.1"),
    (["mer.across_batch_meta_lr=0"], "mer.across_batch_meta_lr must be in (0, 1], got 0"),
    (["model.sharing=all"], "model.sharing must be one of components, options, none, got 'all'"),
    (["collector.launcher=slurm"], "collector.launcher must be one of mp, submitit"),
    (["logger.mode=sometimes"], "logger.mode must be one of auto, online, offline"),
    (["continual.reset_optimizer=1"], "continual.reset_optimizer must be true or false, got 1"),
    (["env.observable_mode=yes"], "env.observable_mode must be true or false, got 'yes'"),
    (["eval.reference_paths=somefile"], "eval.reference_paths must be a list of paths"),
    (["+mer.memory_size=5"], "unknown key mer.memory_size: it is now continual.memory_size"),
    (
        ["model.actor_reads_context=false"],  # nothing to hide without the context
        "model.actor_reads_context=false hides the transition context from the actor: it needs "
        "env.transition_context=true and modular=false",
    ),
    (
        ["model.actor_reads_context=false", "env.transition_context=true", "modular=true"],
        "got env.transition_context=true modular=true",
    ),
    (["+foo=1"], "unknown key foo; the config accepts: algo, modular, seed,"),
    (["~env.tasks"], "env.tasks is missing: it must be a list of tasks"),
    (
        ["algo=sac", "optim.buffer_size=100"],  # fine-tuning: the FIFO replay
        "optim.buffer_size=100 must be >= optim.batch_size=128",
    ),
]


@pytest.mark.parametrize(
    "overrides, message", MORE_CASES, ids=[" ".join(case[0]) for case in MORE_CASES]
)
def test_every_key_is_typed_and_ranged_by_the_schema(config, overrides, message):
    assert message in _refused(config, overrides)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_is_refused(config):
    assert "device=cuda but CUDA is not available" in _refused(config, ["device=cuda"])


@pytest.mark.parametrize(
    "overrides", [[], ["sequence=left_right"], ["sequence=reversed_actuator"]], ids=str
)
@pytest.mark.parametrize("config_name", ["continual_soc", "benchmark", "paper"])
def test_every_shipped_config_and_sequence_passes_and_comes_back_typed(
    config, config_name, overrides
):
    from hydra import compose, initialize_config_dir

    schema, _ = config
    with initialize_config_dir(config_dir=str(RECIPES_CONFIG), version_base="1.3"):
        cfg = compose(config_name, overrides=[*overrides, "optim.lr=1"])
    typed = schema.validate_config(cfg)
    assert isinstance(typed.optim.lr, float) and typed.optim.lr == 1.0  # 1 -> 1.0
    # the schema and the yaml name the same keys (neither has one the other lacks)
    assert _key_tree(typed) == _key_tree(cfg)


def _key_tree(cfg) -> dict:
    """``{key: subtree or None}`` of a config, no interpolation resolved (``run_dir``'s)."""
    from omegaconf import OmegaConf

    def tree(node):
        return {k: tree(v) if isinstance(v, dict) else None for k, v in node.items()}

    return tree(OmegaConf.to_container(cfg, resolve=False))


def test_the_sequence_files_compose_under_the_schema(config):
    schema, _ = config
    for sequence in sorted(p.stem for p in (RECIPES_CONFIG / "sequence").glob("*.yaml")):
        schema.validate_config(_compose([f"sequence={sequence}"]))


def _results_json(path, task="cartpole-balance", curve=((0, 1.0), (100, 5.0))):
    payload = {
        "tasks": [task],
        "curves": {task: [list(p) for p in curve]},
        "config": {"env": {"frames_per_task": 100}},
    }
    path.write_text(json.dumps(payload))
    return path


@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda d: d / "absent.json", "No such file or directory"),
        (lambda d: d, "Is a directory"),
        (lambda d: (d / "x.json").write_text("not json") and d / "x.json", "not JSON"),
        (lambda d: (d / "x.json").write_text("{}") and d / "x.json", "no key 'tasks'"),
        (lambda d: (d / "x.json").write_bytes(b"\xff\xfe\x00") and d / "x.json", ""),
        (lambda d: _results_json(d / "x.json", curve=()), "holds no evaluation"),
    ],
    ids=["missing", "directory", "not-json", "not-results", "binary", "empty-curve"],
)
def test_reference_runs_are_read_before_training(config, tmp_path, make, reason):
    path = make(tmp_path)
    message = _refused(config, [f"eval.reference_paths=[{path}]"])
    assert message.startswith(f"eval.reference_paths[0]='{path}' must be a readable results.json")
    assert reason in message


def test_a_readable_reference_run_passes(config, tmp_path):
    schema, _ = config
    good = _results_json(tmp_path / "ref.json")
    schema.validate_config(_compose([f"eval.reference_paths=[{good}]"]))


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.frames_per_tasks=99", "unknown key env.frames_per_tasks (did you mean"),
        ("mer.memory_size=5", "unknown key mer.memory_size: it is now continual.memory_size"),
        ("model.top_k=2", "unknown key model.top_k: it is now model.k"),
        ("sequence=nope", "Could not find 'sequence/nope'; Available options in 'sequence': "),
    ],
)
def test_hydra_composition_errors_read_as_one_line(config, override, message):
    from hydra.errors import HydraException

    schema, _ = config
    with pytest.raises(HydraException) as info:
        _compose([override])
    text = schema.composition_error_message(info.value)
    assert message in text and "\n" not in text, text
