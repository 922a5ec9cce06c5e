"""Argument and spec checks shared by modules, envs and objectives: specs to widths, clear errors."""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec

__all__ = ["feature_dim", "check_action_spec", "check_positive_int"]


def check_positive_int(name: str, value) -> int:
    """Returns ``value`` if it is an int >= 1 (not a bool), else raises naming ``name``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
    return value


def feature_dim(spec: TensorSpec | int, key: NestedKey, name: str) -> int:
    """Width of a flat float feature from an int, a spec, or a ``Composite`` holding ``key``."""
    if isinstance(spec, bool):
        raise TypeError(f"{name} must be an int, a TensorSpec or a Composite, got {spec!r}.")
    if isinstance(spec, int):
        if spec < 1:
            raise ValueError(f"{name} must be >= 1, got {spec}.")
        return spec
    if isinstance(spec, Composite):
        if key not in spec.keys(True, True):
            raise KeyError(
                f"{name}: key {key!r} not found in the Composite spec (keys: {list(spec.keys(True, True))}). "
                "Concatenate the dm_control observations with CatTensors(out_key=...) first."
            )
        spec = spec[key]
    if not isinstance(spec, TensorSpec):
        raise TypeError(
            f"{name} must be an int, a TensorSpec or a Composite, got {type(spec).__name__}."
        )
    if len(spec.shape) < 1 or not spec.dtype.is_floating_point:
        raise ValueError(
            f"{name} must describe a flat float feature [*B, d], got shape={tuple(spec.shape)}, dtype={spec.dtype}."
        )
    return int(spec.shape[-1])


def check_action_spec(action_spec: TensorSpec) -> Bounded:
    """The intra-option policy is a squashed Gaussian: the action spec must be a finite ``Bounded`` box."""
    if isinstance(action_spec, Composite):
        leaves = list(action_spec.values(True, True))
        if len(leaves) != 1:
            raise ValueError(f"action_spec must hold exactly one action, got {len(leaves)} leaves.")
        action_spec = leaves[0]
    if not isinstance(action_spec, Bounded):
        raise TypeError(
            f"action_spec must be a Bounded (continuous box) spec for a TanhNormal policy, got {type(action_spec).__name__}."
        )
    if not action_spec.dtype.is_floating_point:
        raise ValueError(f"action_spec must be a float spec, got dtype={action_spec.dtype}.")
    low, high = action_spec.space.low, action_spec.space.high
    if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
        raise ValueError("action_spec must have finite bounds with high > low.")
    return action_spec
