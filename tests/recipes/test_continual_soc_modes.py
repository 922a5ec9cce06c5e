"""recipes/continual_soc.py with every kind of mode in ``env.tasks`` (task, reward and physics
modes, dicts with ``name=``): each runs through the command line and is reported under the
mode's own name (the name the hidden-mode env gives it) in results.json, the summary table,
the plots' run and the W&B keys, also when a run is resumed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.recipes.test_continual_soc import EAGER, SCRIPT, TINY_BUDGET, _compose
from tests.wandb_offline import find_offline_runs, read_offline_history
from torchrl_options.envs import env_mode_names, make_hidden_mode_env

TINY = TINY_BUDGET  # the tasks are what these tests vary

PHYSICS = {"base": "cartpole-balance", "gravity": [0, 0, -4.9]}
NAMED = {"base": "cartpole-swingup", "name": "swingup-heavy", "body_mass_scale": 2.0}
# the same tasks as Hydra command-line overrides
CLI = {
    "physics": (
        "env.tasks=[cartpole-balance,{base:cartpole-balance,gravity:[0,0,-4.9]}]",
        ["cartpole-balance", PHYSICS],
    ),
    "reward+named": (
        "env.tasks=[cartpole-balance_left,"
        "{base:cartpole-swingup,name:swingup-heavy,body_mass_scale:2.0}]",
        ["cartpole-balance_left", NAMED],
    ),
}


def _env_names(descriptions: list) -> list[str]:
    """The names the hidden-mode env gives these modes (independent of the recipe)."""
    env = make_hidden_mode_env(descriptions, seed=0)
    try:
        return env_mode_names(env)
    finally:
        env.close()


def _check_names(run_dir: Path, names: list[str], results: dict) -> None:
    assert results["tasks"] == names
    assert list(results["curves"]) == names
    assert list(results["final_returns"]) == names
    assert all(results["curves"][name] for name in names)  # evaluated under that name
    for png in ("performance_matrix.png", "learning_curves.png"):
        assert (run_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("kind", list(CLI))
def test_every_mode_kind_runs_through_the_cli_under_its_own_name(tmp_path, kind):
    override, descriptions = CLI[kind]
    names = _env_names(descriptions)
    assert names[1] in ("cartpole-balance[gravity=(0.0, 0.0, -4.9)]", "swingup-heavy")
    run_dir = tmp_path / "run"
    algo = "sac" if kind == "physics" else "soc_moe_mer"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            *EAGER,
            f"algo={algo}",
            f"run_dir={run_dir}",
            *TINY,
            override,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    results = json.loads((run_dir / "results.json").read_text())
    _check_names(run_dir, names, results)
    # the printed summary table: one column header per task, one row per task
    header = next(line for line in out.stdout.splitlines() if line.startswith("after \\ eval"))
    for name in names:
        assert name in header, (name, header)
        assert any(line.startswith(name + " ") for line in out.stdout.splitlines()), out.stdout
    assert "'base'" not in out.stdout  # no task is named after a dict's repr
    (wandb_run,) = find_offline_runs(run_dir / "wandb")
    logged = {key for row in read_offline_history(wandb_run) for key in row}
    assert {f"eval/{name}" for name in names} <= logged, sorted(logged)
    assert not any("base" in key for key in logged)


def test_resume_keeps_the_modes_names(recipe, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    descriptions = ["cartpole-balance_left", PHYSICS]
    names = _env_names(descriptions)
    overrides = [
        "algo=sac",
        f"run_dir={run_dir}",
        *TINY,
        "env.tasks=[cartpole-balance_left,{base:cartpole-balance,gravity:[0,0,-4.9]}]",
        "logger.backend=csv",
    ]

    class Crash(Exception):
        pass

    real_save = recipe.save_checkpoint

    def save_then_crash(path, payload):  # the process dies right after its first checkpoint
        real_save(path, payload)
        raise Crash

    monkeypatch.setattr(recipe, "save_checkpoint", save_then_crash)
    with pytest.raises(Crash):
        recipe.train(_compose(overrides), run_dir)
    monkeypatch.setattr(recipe, "save_checkpoint", real_save)
    assert not (run_dir / "results.json").exists()

    results = recipe.train(_compose([*overrides, "resume=true"]), run_dir)
    assert results["resumed_from_frames"] == 100 and results["frames"] == 200
    _check_names(run_dir, names, results)
    # the curves carried over from before the crash continue under the same names
    assert results["curves"][names[0]][0][0] == 0

    # a checkpoint of other tasks is refused, naming both task lists
    from continual_soc_schema import ConfigError

    other = [o for o in overrides if not o.startswith("env.tasks=")]
    with pytest.raises(ConfigError, match="was trained on tasks"):
        recipe.train(
            _compose([*other, "env.tasks=[cartpole-balance,cartpole-swingup]", "resume=true"]),
            run_dir,
        )


@pytest.mark.parametrize(
    "tasks, message",
    [
        (
            "[cartpole-balance,{base:cartpole-balance}]",
            "must not repeat a task (one pass, never revisited), got ['cartpole-balance', "
            "'cartpole-balance']; repeated: ['cartpole-balance']",
        ),
        (
            "[{base:cartpole-balance,gravity:[0,0,-4.9]},{gravity:[0,0,-4.9],base:cartpole-balance}]",
            "must not repeat a task",
        ),
        ("[cartpole-balance,{base:cartpole-swingup,name:cartpole-balance}]", "must not repeat"),
        ("cartpole-balance", "env.tasks must be a list"),
    ],
    ids=["string-and-dict", "dict-key-order", "name-clash", "not-a-list"],
)
def test_validate_config_compares_tasks_by_mode_name(recipe, tasks, message):
    from continual_soc_schema import ConfigError, validate_config

    with pytest.raises(ConfigError) as info:
        validate_config(_compose([f"env.tasks={tasks}"]))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_task_names_resolve_every_mode_kind(recipe):
    from continual_soc_utils import task_names

    descriptions = ["cartpole-balance", "cartpole-balance_left", PHYSICS, NAMED]
    cfg = _compose(
        [
            "env.tasks=[cartpole-balance,cartpole-balance_left,"
            "{base:cartpole-balance,gravity:[0,0,-4.9]},"
            "{base:cartpole-swingup,name:swingup-heavy,body_mass_scale:2.0}]"
        ]
    )
    assert task_names(cfg) == _env_names(descriptions)
