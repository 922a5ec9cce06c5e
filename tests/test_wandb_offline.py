"""Reading an offline W&B run back (real wandb, offline mode)."""

import hashlib

import numpy as np
import pytest
from torchrl.record.loggers import WandbLogger

from tests.wandb_offline import (
    find_offline_runs,
    offline_media_file,
    read_offline_history,
    read_offline_summary,
)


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


def test_offline_run_images_and_summary_are_read_back(tmp_path, monkeypatch):
    import wandb
    from PIL import Image

    monkeypatch.chdir(tmp_path)
    png = tmp_path / "matrix.png"
    Image.fromarray(np.arange(48, dtype=np.uint8).reshape(4, 4, 3)).save(png)
    logger = WandbLogger(
        exp_name="t", offline=True, save_dir=str(tmp_path), project="p", log_env_packages=False
    )
    logger.log_metrics({"eval/a": 0.25}, step=10)
    logger.log_metrics({"eval/a": 0.75}, step=20)
    logger.experiment.log({"plots/matrix": wandb.Image(str(png)), "images/step": 20})
    logger.experiment.summary["final/score"] = 3.5
    logger.experiment.finish()
    (run,) = find_offline_runs(tmp_path)
    rows = read_offline_history(run)
    (image_row,) = [r for r in rows if "plots/matrix" in r]
    image = image_row["plots/matrix"]  # one media value, not one flattened key per field
    assert image["_type"] == "image-file" and image["format"] == "png"
    media = offline_media_file(run, image)
    assert media.read_bytes() == png.read_bytes()  # the file `wandb sync` uploads
    assert hashlib.sha256(media.read_bytes()).hexdigest() == image["sha256"]
    summary = read_offline_summary(run)
    assert summary["eval/a"] == 0.75 and summary["final/score"] == 3.5  # last value, writes
    assert summary["plots/matrix"]["path"] == image["path"]
    with pytest.raises(ValueError, match="media dict"):
        offline_media_file(run, 0.75)


def test_bad_file_is_rejected(tmp_path):
    (tmp_path / "run-x.wandb").write_bytes(b"nope")
    with pytest.raises(ValueError, match="header"):
        read_offline_history(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_offline_history(tmp_path / "missing")
