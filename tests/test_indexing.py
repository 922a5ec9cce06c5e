"""gather_option: one gather along the option axis, hand-computed."""

import pytest
import torch

from torchrl_options._indexing import gather_option


def test_last_dim_picks_each_samples_option_and_broadcasts_ensembles():
    values = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])  # [B=2, n=3]
    option = torch.tensor([2, 0])
    assert gather_option(values, option).tolist() == [3.0, 4.0]
    ensemble = torch.stack([values, 10 * values])  # [E=2, B, n]
    assert gather_option(ensemble, option).tolist() == [[3.0, 4.0], [30.0, 40.0]]
    assert gather_option(values, option.int()).tolist() == [3.0, 4.0]  # cast to int64


def test_second_to_last_dim_picks_feature_vectors():
    values = torch.arange(12.0).view(2, 3, 2)  # [B=2, n=3, d=2]
    expected = [[2.0, 3.0], [10.0, 11.0]]
    assert gather_option(values, torch.tensor([1, 2]), dim=-2).tolist() == expected
    assert gather_option(values, torch.tensor([[1], [2]]), dim=-2).tolist() == expected


def test_gradient_reaches_only_the_gathered_entries():
    values = torch.zeros(2, 3, requires_grad=True)
    gather_option(values, torch.tensor([1, 1])).sum().backward()
    assert values.grad.tolist() == [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]


def test_other_dims_raise():
    with pytest.raises(ValueError, match="dim must be -1"):
        gather_option(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long), dim=0)
