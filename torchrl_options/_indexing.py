"""Gather-by-option, shared by the option networks, the option selector and the loss terms."""

from __future__ import annotations

import torch

__all__ = ["gather_option"]


def gather_option(values: torch.Tensor, option: torch.Tensor, *, dim: int = -1) -> torch.Tensor:
    """The entry of each sample's option along the option axis ``dim`` of ``values``.

    * ``dim=-1``: ``values [..., *B, n]`` (one value per option: option values, termination
      probabilities), ``option [*B]`` -> ``[..., *B]``; leading (ensemble) dims of ``values``
      are broadcast over.
    * ``dim=-2``: ``values [*B, n, d]`` (one feature vector per option, the option-indexed
      networks' outputs), ``option [*B]`` or ``[*B, 1]`` -> ``[*B, d]``.

    One ``gather``, no loop over options (``torch.vmap``-compatible); ``option`` is cast to
    int64 when it is not already.

    Examples:
        >>> import torch
        >>> gather_option(torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]), torch.tensor([2, 0]))
        tensor([3., 4.])
        >>> gather_option(torch.arange(12.0).view(2, 3, 2), torch.tensor([[1], [2]]), dim=-2)
        tensor([[ 2.,  3.],
                [10., 11.]])
    """
    if option.dtype != torch.int64:
        option = option.long()
    if dim == -1:
        if option.shape != values.shape[:-1]:
            option = option.expand(*values.shape[:-1])
        index = option.unsqueeze(-1)
    elif dim == -2:
        batch_shape = values.shape[:-2]
        if option.shape == (*batch_shape, 1):
            option = option.squeeze(-1)
        index = option.unsqueeze(-1).unsqueeze(-1).expand(*batch_shape, 1, values.shape[-1])
    else:
        raise ValueError(f"dim must be -1 (values [..., n]) or -2 (values [..., n, d]), got {dim}.")
    return values.gather(dim, index).squeeze(dim)
