"""Tests of the PNG plots: files are written, are PNGs of a sensible size, reject bad input."""

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from torchrl_options.evaluation import (
    plot_expert_usage,
    plot_learning_curves,
    plot_performance_matrix,
)


def _assert_png(path):
    with open(path, "rb") as file:
        assert file.read(8) == b"\x89PNG\r\n\x1a\n"
    image = imread(path)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 0  # not a blank canvas


def test_performance_matrix_heatmap_is_written_with_nan_cells(tmp_path):
    R = np.array([[0.8, np.nan], [0.6, 0.9]])
    path = plot_performance_matrix(R, ["balance", "swingup"], tmp_path / "sub" / "R.png")
    assert path == tmp_path / "sub" / "R.png"
    _assert_png(path)


def test_performance_matrix_rejects_mismatched_names(tmp_path):
    with pytest.raises(ValueError, match="task_names has 1 names for 2 columns"):
        plot_performance_matrix(np.zeros((2, 2)), ["a"], tmp_path / "R.png")


def test_learning_curves_with_boundaries_are_written(tmp_path):
    curves = {"balance": ([0, 10, 20], [0.1, 0.5, 0.9]), "swingup": [0.0, 0.2, 0.4]}
    path = plot_learning_curves(curves, tmp_path / "curves.png", task_boundaries=[10])
    _assert_png(path)
    with pytest.raises(ValueError, match="x has shape"):
        plot_learning_curves({"a": ([0, 1], [0.0])}, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="at least one curve"):
        plot_learning_curves({}, tmp_path / "none.png")


def test_expert_usage_heatmaps_one_panel_per_layer(tmp_path):
    usage = {"": torch.rand(3, 8), "critic": np.full((2, 4), 0.25)}  # tensors or arrays
    path = plot_expert_usage(usage, tmp_path / "sub" / "usage.png", "expert usage per option")
    assert path == tmp_path / "sub" / "usage.png"
    _assert_png(path)
    assert plot_expert_usage({}, tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()
