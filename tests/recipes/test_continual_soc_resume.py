"""Resumes that are checked: a changed config is refused with the differing keys, a finished run
is not retrained, and a damaged checkpoint gives one error line naming the file."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.recipes.test_continual_soc import EAGER, SCRIPT, TINY, _compose

SMALL = [
    *TINY,
    "env.tasks=[cartpole-balance]",
    "logger.backend=none",
    "algo=soc",
    "checkpoint.interval_frames=50",  # two checkpoints: the first is kept as .prev
]


@pytest.fixture
def finished_run(recipe, tmp_path):
    run_dir = tmp_path / "run"
    results = recipe.train(_compose([f"run_dir={run_dir}", *SMALL]), run_dir)
    return run_dir, results


def test_resuming_a_finished_run_says_so_and_rewrites_nothing(recipe, finished_run, capsys):
    run_dir, results = finished_run
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
    again = recipe.train(_compose([f"run_dir={run_dir}", "resume=true", *SMALL]), run_dir)
    assert again == results
    assert "already finished" in capsys.readouterr().out
    after = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
    assert after == before  # no file rewritten


@pytest.mark.parametrize(
    "override, key",
    [
        ("algo=sac", "algo"),
        ("model.num_options=3", "model.num_options"),
        ("loss.gamma=0.9", "loss.gamma"),
    ],
)
def test_resuming_with_another_config_is_refused_naming_the_keys(
    recipe,
    finished_run,
    override,
    key,
):
    run_dir, _ = finished_run
    cfg = _compose([f"run_dir={run_dir}", "resume=true", *SMALL, override])
    with pytest.raises(recipe.ConfigError, match=rf"config differs .* in {key}: "):
        recipe.train(cfg, run_dir)


def test_keys_that_cannot_change_a_result_may_change_on_resume(recipe, finished_run):
    run_dir, results = finished_run
    cfg = _compose([f"run_dir={run_dir}", "resume=true", *SMALL, "logger.backend=csv"])
    assert recipe.train(cfg, run_dir) == results


def test_compile_auto_is_compared_as_the_mode_it_resolves_to(recipe, finished_run):
    # the checkpoint keeps the mode a run chose: compiled and eager runs of a seed differ
    from torch._inductor import config as inductor_config

    run_dir, results = finished_run  # run eager (compile.compile=false)
    cfg = _compose([f"run_dir={run_dir}", "resume=true", *SMALL, "compile.compile=auto"])
    with inductor_config.patch({"cpp.cxx": ("no-such-c++-compiler",)}):
        assert recipe.train(cfg, run_dir) == results  # auto resolves to eager: the same mode
    with pytest.raises(recipe.ConfigError, match=r"in compile\.compile: False -> True"):
        recipe.train(cfg, run_dir)  # auto compiles on this machine: a switch, refused


def test_a_damaged_checkpoint_on_resume_is_one_error_line_naming_it(finished_run):
    run_dir, _ = finished_run
    (run_dir / "results.json").unlink()
    ckpt = run_dir / "checkpoint.pt"
    data = bytearray(ckpt.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 64):
        data[i] ^= 0xFF
    ckpt.write_bytes(bytes(data))
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *EAGER, f"run_dir={run_dir}", "resume=true", *SMALL],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 1, out.stderr[-2000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"checkpoint {ckpt} is damaged" in errors[0], out.stderr[-2000:]
    assert "checkpoint.pt.prev is intact" in errors[0]
    assert "Traceback" not in out.stderr


class _Killed(BaseException):
    """Stands for a kill right after a checkpoint (BaseException: nothing in train() catches it)."""


@pytest.mark.parametrize("algo", ["sac", "soc_moe_mer"])
def test_a_run_killed_after_a_checkpoint_and_resumed_reproduces_the_uninterrupted_run(
    recipe, tmp_path, monkeypatch, algo
):
    # max_episode_steps=35: the checkpoint at frame 150 falls in the middle of an episode of
    # task 2, after updates, a task change (replay emptied / reservoir kept) and evaluations.
    args = [*TINY, f"algo={algo}", "logger.backend=none", "env.max_episode_steps=35",
            "checkpoint.interval_frames=50"]  # fmt: skip
    whole_dir, killed_dir = tmp_path / "whole", tmp_path / "killed"
    whole = recipe.train(_compose([f"run_dir={whole_dir}", *args]), whole_dir)

    real_save = recipe.save_checkpoint

    def save_then_die(path, state, **kwargs):
        real_save(path, state, **kwargs)
        if state["progress"]["frames"] == 150:
            raise _Killed

    monkeypatch.setattr(recipe, "save_checkpoint", save_then_die)
    with pytest.raises(_Killed):
        recipe.train(_compose([f"run_dir={killed_dir}", *args]), killed_dir)
    monkeypatch.setattr(recipe, "save_checkpoint", real_save)
    resumed = recipe.train(_compose([f"run_dir={killed_dir}", *args, "resume=true"]), killed_dir)

    assert resumed["resumed_from_frames"] == 150
    assert resumed["R_raw"] == whole["R_raw"]  # bit for bit (json floats round-trip exactly)
    assert resumed["curves"] == whole["curves"]
    # each evaluation point's training-loop time, the killed process's seconds carried on
    for run in (whole, resumed):
        frames = [f for f, _ in run["eval_wall_s"]]
        assert frames == sorted({f for curve in run["curves"].values() for f, _ in curve})
        seconds = [s for _, s in run["eval_wall_s"]]
        assert seconds[0] == 0.0 and seconds == sorted(seconds) and seconds[-1] > 0
    killed_s = dict(resumed["eval_wall_s"])[150]
    assert dict(resumed["eval_wall_s"])[200] > killed_s  # not restarted from 0 on resume
    assert resumed["final_returns"] == whole["final_returns"]
