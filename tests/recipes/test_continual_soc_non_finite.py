"""The recipe under fault injection: non-finite transitions never reach a buffer or an update,
and a run whose updates keep being non-finite stops with one clear error line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from torchrl.envs import Transform

from tests.recipes.test_continual_soc import EAGER, SCRIPT, TINY, _compose


class PoisonReward(Transform):
    """A real TorchRL transform that writes NaN (or inf) into every ``period``-th reward."""

    def __init__(self, period: int = 7, value: float = float("nan")) -> None:
        super().__init__(in_keys=["reward"], out_keys=["reward"])
        self.period, self.value, self.count = period, value, 0

    def _step(self, tensordict, next_tensordict):
        self.count += 1
        if self.count % self.period == 0:
            next_tensordict.set("reward", torch.full_like(next_tensordict["reward"], self.value))
        return next_tensordict


@pytest.mark.parametrize("algo", ["sac", "soc_moe_mer"])
def test_non_finite_transitions_are_dropped_before_buffers_and_counted(
    recipe,
    tmp_path,
    monkeypatch,
    algo,
):
    import continual_soc_utils

    make_env = continual_soc_utils.make_env

    def poisoned_env(cfg, **kwargs):
        env = make_env(cfg, **kwargs)
        if kwargs.get("schedule"):  # the training env, not the evaluation env
            env.append_transform(PoisonReward())
        return env

    monkeypatch.setattr(continual_soc_utils, "make_env", poisoned_env)
    run_dir = tmp_path / "run"
    cfg = _compose([f"algo={algo}", f"run_dir={run_dir}", *TINY, "logger.backend=csv"])
    results = recipe.train(cfg, run_dir)
    assert results["frames"] == 200
    csv = run_dir / "csv" / "continual_soc" / "scalars" / "train"
    dropped = [
        float(line.split(",")[1])
        for line in (csv / "non_finite_transitions.csv").read_text().splitlines()
    ]
    assert dropped[-1] == 200 // 7  # every 7th transition, counted
    skipped = [
        float(line.split(",")[1]) for line in (csv / "skipped_updates.csv").read_text().splitlines()
    ]
    assert skipped[-1] == 0  # none reached an update
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    for key, value in state["loss"].items():
        assert torch.isfinite(value).all(), key


def test_consecutive_non_finite_updates_stop_the_run_with_one_error_line(tmp_path):
    # alpha = 1e300 is a valid config (a finite number > 0) that overflows float32 (the loss's
    # log_alpha.exp() is inf): every SAC loss is non-finite, each update is skipped, 3 in a row stop
    args = [
        "algo=sac", "loss.alpha_init=1e300", "optim.max_consecutive_skips=3", *TINY,
        "env.tasks=[cartpole-balance]", "logger.backend=none", f"hydra.run.dir={tmp_path}",
    ]  # fmt: skip
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *EAGER, *args], capture_output=True, text=True, timeout=300,
        cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 1, out.stderr[-2000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "3 consecutive updates had a non-finite loss" in errors[0]
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "results.json").exists()
    _ = json  # results are not written for a stopped run
