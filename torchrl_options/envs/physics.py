"""Physics modes: changes of the MuJoCo model, applied on top of saved defaults.

A physics mode (paper §2: the HM-MDP modes may differ in the transition function Y)
rewrites model fields -- gravity, body masses, actuator gears (sign included), friction,
geometry sizes. :class:`ModelDefaults` keeps the defaults so that leaving a mode writes
them back bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["ModelDefaults", "PhysicsChange"]


def _float(name: str, value: Any, expected: str) -> float:
    """``float(value)``, or a ``ValueError`` naming ``name`` and the ``expected`` form."""
    if isinstance(value, str | bytes | bool):
        raise ValueError(f"{name} must be {expected}, got {value!r}.")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {expected}, got {value!r}.") from None


def _floats(name: str, value: Any, expected: str) -> tuple[float, ...]:
    """A tuple of floats from a sequence of numbers (not a string), else a ``ValueError``."""
    if isinstance(value, str | bytes) or not hasattr(value, "__iter__"):
        raise ValueError(f"{name} must be {expected}, got {value!r}.")
    return tuple(_float(name, v, expected) for v in value)


@dataclass(frozen=True)
class PhysicsChange:
    """Changes of the MuJoCo model that define a physics mode.

    Every field left at ``None`` keeps the model's default. Scales multiply the model's
    default values (captured once when the environment is built), never the current ones,
    so applying a change twice is the same as applying it once.

    Args:
        gravity (tuple of 3 floats, optional): ``model.opt.gravity``.
        body_mass_scale (float, optional): multiplies ``body_mass`` and ``body_inertia``
            (the mass distribution keeps its shape). Must be > 0.
        actuator_gear_scale (float or sequence of floats, optional): multiplies
            ``actuator_gear`` (one value, or one per actuator). A negative value flips the
            actuator's sign. Must be finite.
        friction_scale (float, optional): multiplies ``geom_friction``. Must be >= 0.
        geom_size_scale (float, optional): multiplies ``geom_size`` (and the bounding
            ``geom_rbound`` / ``geom_aabb`` used by collision) of every non-plane geom.
            Masses and inertias are not recomputed (they were computed at compile time).
            Must be > 0.

    Examples:
        >>> PhysicsChange(gravity=[0, 0, -4.9], actuator_gear_scale=-1).short_name()
        'gravity=(0.0, 0.0, -4.9),actuator_gear_scale=-1.0'
    """

    gravity: tuple[float, float, float] | None = None
    body_mass_scale: float | None = None
    actuator_gear_scale: float | tuple[float, ...] | None = None
    friction_scale: float | None = None
    geom_size_scale: float | None = None

    def __post_init__(self) -> None:
        if self.gravity is not None:
            expected = "3 finite floats (x, y, z), e.g. [0, 0, -9.81]"
            gravity = _floats("gravity", self.gravity, expected)
            if len(gravity) != 3 or not all(math.isfinite(g) for g in gravity):
                raise ValueError(f"gravity must be {expected}, got {self.gravity!r}.")
            object.__setattr__(self, "gravity", gravity)
        gear_form = "a finite float or a sequence of finite floats (one per actuator)"
        if isinstance(self.actuator_gear_scale, str | bytes):
            raise ValueError(
                f"actuator_gear_scale must be {gear_form}, got {self.actuator_gear_scale!r}."
            )
        if isinstance(self.actuator_gear_scale, Sequence):
            gear = _floats("actuator_gear_scale", self.actuator_gear_scale, gear_form)
            object.__setattr__(self, "actuator_gear_scale", gear)
        for name, low, strict in (
            ("body_mass_scale", 0.0, True),
            ("friction_scale", 0.0, False),
            ("geom_size_scale", 0.0, True),
        ):
            value = getattr(self, name)
            if value is None:
                continue
            bound = "> 0" if strict else ">= 0"
            value = _float(name, value, f"a finite float {bound}")
            if not math.isfinite(value) or value < low or (strict and value == low):
                raise ValueError(f"{name} must be a finite float {bound}, got {value!r}.")
            object.__setattr__(self, name, value)
        gear = self.actuator_gear_scale
        if gear is not None:
            values = (
                gear
                if isinstance(gear, tuple)
                else (_float("actuator_gear_scale", gear, gear_form),)
            )
            if not all(math.isfinite(g) for g in values):
                raise ValueError(f"actuator_gear_scale must be {gear_form}, got {gear!r}.")
            if not isinstance(gear, tuple):
                object.__setattr__(self, "actuator_gear_scale", float(gear))

    def is_empty(self) -> bool:
        """``True`` when no field is set (the default physics)."""
        return all(getattr(self, f.name) is None for f in fields(self))

    def short_name(self) -> str:
        """Compact ``key=value`` summary used in default mode names."""
        parts = []
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                parts.append(f"{f.name}={value}")
        return ",".join(parts)


class ModelDefaults:
    """The default values of the model fields a :class:`PhysicsChange` may write.

    Captured once from a freshly built physics; :meth:`apply` writes ``defaults ∘ change``
    and :meth:`restore` writes the defaults back, bit for bit, so that leaving a physics
    mode restores the original dynamics exactly.

    Args:
        model: a dm_control ``physics.model`` (MuJoCo ``MjModel`` wrapper).

    Examples:
        >>> from dm_control import suite
        >>> model = suite.load("cartpole", "balance").physics.model
        >>> defaults = ModelDefaults(model)
        >>> defaults.apply(model, PhysicsChange(actuator_gear_scale=-2.0))
        >>> float(model.actuator_gear[0, 0])
        -20.0
        >>> defaults.restore(model)
        >>> float(model.actuator_gear[0, 0])
        10.0
    """

    _FIELDS = (
        "body_mass",
        "body_inertia",
        "actuator_gear",
        "geom_friction",
        "geom_size",
        "geom_rbound",
        "geom_aabb",
    )

    def __init__(self, model: Any) -> None:
        self.gravity = np.array(model.opt.gravity, copy=True)
        self.arrays = {name: np.array(getattr(model, name), copy=True) for name in self._FIELDS}
        # Planes carry their rendering extent in geom_size; scaling it would move nothing.
        self.non_plane = np.asarray(model.geom_type) != 0  # mjGEOM_PLANE == 0
        self.num_actuators = int(model.nu)

    def check(self, change: PhysicsChange, mode_name: str) -> None:
        """Raises if ``change`` cannot apply to this model (e.g. wrong number of gears)."""
        gear = change.actuator_gear_scale
        if isinstance(gear, tuple) and len(gear) != self.num_actuators:
            raise ValueError(
                f"Mode {mode_name!r}: actuator_gear_scale has {len(gear)} values but the "
                f"model has {self.num_actuators} actuators."
            )

    def restore(self, model: Any) -> None:
        """Writes every default value back into ``model``."""
        model.opt.gravity[:] = self.gravity
        for name, value in self.arrays.items():
            getattr(model, name)[...] = value

    def apply(self, model: Any, change: PhysicsChange | None) -> None:
        """Restores the defaults, then writes ``change`` on top of them."""
        self.restore(model)
        if change is None or change.is_empty():
            return
        if change.gravity is not None:
            model.opt.gravity[:] = change.gravity
        if change.body_mass_scale is not None:
            model.body_mass[...] = self.arrays["body_mass"] * change.body_mass_scale
            model.body_inertia[...] = self.arrays["body_inertia"] * change.body_mass_scale
        if change.actuator_gear_scale is not None:
            scale = np.asarray(change.actuator_gear_scale, dtype=np.float64).reshape(-1, 1)
            model.actuator_gear[...] = self.arrays["actuator_gear"] * scale
        if change.friction_scale is not None:
            model.geom_friction[...] = self.arrays["geom_friction"] * change.friction_scale
        if change.geom_size_scale is not None:
            rows = self.non_plane
            scale = change.geom_size_scale
            for name in ("geom_size", "geom_rbound", "geom_aabb"):
                value = self.arrays[name].copy()
                value[rows] = value[rows] * scale
                getattr(model, name)[...] = value
