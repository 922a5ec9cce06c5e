"""Tests of the PNG plots: files are written, are PNGs of a sensible size, reject bad input."""

import numpy as np
import pytest
from matplotlib.image import imread

from torchrl_options.evaluation import plot_learning_curves, plot_performance_matrix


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
