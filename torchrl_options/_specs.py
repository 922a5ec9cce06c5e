"""Argument and spec checks shared by modules, envs and objectives: specs to widths, clear errors.

It also builds the one spec that both ``envs`` and ``modules`` need, the option carried across
steps (:func:`make_option_primer`): the env appends it, the option selector offers it as its
``make_tensordict_primer``, and neither subpackage imports the other.
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, TensorSpec
from torchrl.envs import TensorDictPrimer

__all__ = [
    "feature_dim",
    "check_action_spec",
    "check_num_options",
    "check_positive_int",
    "make_option_primer",
]


def check_positive_int(name: str, value) -> int:
    """Returns ``value`` if it is an int >= 1 (not a bool), else raises naming ``name``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
    return value


def check_num_options(num_options: int) -> int:
    """Validates ``num_options`` (an int >= 1) and returns it."""
    return check_positive_int("num_options", num_options)


def make_option_primer(num_options: int, *, option_key: NestedKey = "option") -> TensorDictPrimer:
    """A ``TensorDictPrimer`` that carries the current option ``option`` (``[*B]`` int64) across steps.

    Reset value 0; the policy re-selects on ``is_init`` anyway. Public as
    :func:`torchrl_options.envs.make_option_primer` (the key layout is described in
    :mod:`torchrl_options.envs.builders`) and as ``OptionSelector.make_tensordict_primer``.

    Examples:
        >>> from torchrl.envs import Compose, DMControlEnv, InitTracker, TransformedEnv
        >>> env = TransformedEnv(DMControlEnv("cartpole", "balance"), Compose(InitTracker(), make_option_primer(4)))
        >>> env.reset()["option"]
        tensor(0)
    """
    check_num_options(num_options)
    spec = Composite({option_key: Categorical(num_options, shape=(), dtype=torch.int64)})
    return TensorDictPrimer(spec, default_value=0, expand_specs=True)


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
