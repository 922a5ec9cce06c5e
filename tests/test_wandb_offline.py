"""Reading an offline W&B run back (real wandb, offline mode)."""

import pytest
from torchrl.record.loggers import WandbLogger

from torchrl_options.wandb_offline import find_offline_runs, read_offline_history


def test_offline_run_history_is_read_back_including_records_larger_than_a_block(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    logger = WandbLogger(
        exp_name="t", offline=True, save_dir=str(tmp_path), project="p", log_env_packages=False
    )
    logger.log_scalar("train/loss", 1.5, step=10)
    logger.log_scalar("train/loss", 0.5, step=20)
    wide = {f"wide/metric_{i:04d}": float(i) for i in range(3000)}  # one record > 32 KiB
    logger.log_metrics(wide, step=30)
    logger.experiment.finish()
    (run,) = find_offline_runs(tmp_path)
    rows = read_offline_history(run)
    losses = [(r["train/step"], r["train/loss"]) for r in rows if "train/loss" in r]
    assert losses == [(10, 1.5), (20, 0.5)]
    (wide_row,) = [r for r in rows if "wide/metric_0000" in r]
    assert wide_row["wide/metric_2999"] == 2999.0


def test_bad_file_is_rejected(tmp_path):
    (tmp_path / "run-x.wandb").write_bytes(b"nope")
    with pytest.raises(ValueError, match="header"):
        read_offline_history(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_offline_history(tmp_path / "missing")
