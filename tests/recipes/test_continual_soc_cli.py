"""The recipe's command line refuses a bad config with one ``error:`` line and exit code 2,
before any frame (issue 15, item 3): hydra's composition errors, the schema's checks and the
device check alike.

The cases run forked from one interpreter (``tests/recipes/recipe_cli.py``: one import of torch
and TorchRL instead of one per case); two cases also run as plain subprocesses, and the two must
agree. The cases run with the yaml's own ``compile.compile`` (``auto``): a refusal comes before
any compilation.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from tests.recipes.recipe_cli import run_cli_cases
from tests.recipes.test_continual_soc import SCRIPT

BAD_CONFIGS = [
    ("algo=ppo", "unknown algo 'ppo'"),
    ("model.k=99", "model.k must be in [1, model.num_experts=16]"),
    ("seed=abc", "seed must be an integer"),
    ("env.tasks=[cartpole-balance,walker-walk]", "env.tasks must all be tasks of one"),
    ("+env.frames_per_tasks=99", "unknown key env.frames_per_tasks"),
    ("env.frames_per_tasks=99", "unknown key env.frames_per_tasks"),  # hydra's own error
    ("eval.reference_paths=[absent.json]", "eval.reference_paths[0]='absent.json'"),
    ("sequence=nope", "Could not find 'sequence/nope'"),
]
if not torch.cuda.is_available():
    BAD_CONFIGS.append(("device=cuda", "device=cuda but CUDA is not available"))

# a user's HYDRA_FULL_ERROR would show hydra's traceback on purpose: not set here
ENV = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
ENV.pop("HYDRA_FULL_ERROR", None)


def _argv(run_dir, override: str) -> list[str]:
    return [f"hydra.run.dir={run_dir}", f"run_dir={run_dir}", override]


@pytest.fixture(scope="module")
def refusals(tmp_path_factory):
    """``{override: (CliResult, run_dir)}`` for every case of ``BAD_CONFIGS``."""
    root = tmp_path_factory.mktemp("cli")
    dirs = []
    for index, _ in enumerate(BAD_CONFIGS):
        dirs.append(root / f"run{index}")
        dirs[-1].mkdir()
    cases = [
        {"argv": _argv(run_dir, override), "cwd": run_dir}
        for run_dir, (override, _) in zip(dirs, BAD_CONFIGS)
    ]
    results = run_cli_cases(SCRIPT, cases, root / "harness", ENV, timeout=300)
    return {
        override: (result, run_dir)
        for (override, _), result, run_dir in zip(BAD_CONFIGS, results, dirs)
    }


@pytest.mark.parametrize("override, message", BAD_CONFIGS)
def test_bad_config_on_the_command_line_is_one_error_line_exit_2_before_any_frame(
    refusals, override, message
):
    out, run_dir = refusals[override]
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], out.stderr
    assert not (run_dir / "checkpoint.pt").exists() and not (run_dir / "results.json").exists()


# hydra's composition error (through cli()'s HYDRA_FULL_ERROR handling) and a schema refusal
# (through main()'s ConfigError handler, after hydra set up its logging and run dir)
@pytest.mark.parametrize("override", ["sequence=nope", "model.k=99"])
def test_the_forked_cases_agree_with_a_plain_subprocess(refusals, tmp_path, override):
    plain = subprocess.run(
        [sys.executable, str(SCRIPT), *_argv(tmp_path, override)],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=tmp_path,
        timeout=120,
    )
    forked, run_dir = refusals[override]
    assert forked.returncode == plain.returncode == 2
    assert forked.stderr == plain.stderr.replace(str(tmp_path), str(run_dir))


def test_the_harness_reports_cases_that_run_crash_and_hang(tmp_path):
    # a test of the harness itself: exit codes and output other than exit 2 come back as well,
    # and a case past its time limit is killed
    script = tmp_path / "job.py"
    script.write_text(
        "import sys, time\n"
        "if __name__ == '__main__':\n"
        "    if sys.argv[1] == 'ok':\n        print('trained')\n"
        "    elif sys.argv[1] == 'hang':\n        time.sleep(60)\n"
        "    else:\n        raise ValueError('boom')\n"
    )
    cases = [{"argv": ["ok"]}, {"argv": ["crash"]}, {"argv": ["hang"]}]
    ok, crash, hang = run_cli_cases(script, cases, tmp_path / "harness", ENV, timeout=2)
    assert (ok.returncode, ok.stdout, ok.stderr) == (0, "trained\n", "")
    assert crash.returncode == 1 and "ValueError: boom" in crash.stderr
    assert hang.returncode == -9 and hang.stderr == "[killed after 2 s]\n"
