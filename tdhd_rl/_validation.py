"""Argument checks shared by the constructors: each error names the argument and its value."""
from __future__ import annotations

from numbers import Integral


def check_int(name: str, value, *, minimum: int | None = None) -> int:
    """``value`` as an int; ``TypeError`` if it is not an integer, ``ValueError`` below ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}.")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return int(value)


def check_observation_mode(value, *, where: str) -> tuple[bool, bool]:
    """``(images, tracked)``: whether observation mode ``value`` (one of
    :data:`tdhd_rl.keys.OBSERVATION_MODES`) carries the camera views and the tracked object
    state; ``ValueError`` naming ``where`` the value came from and the valid modes otherwise."""
    from tdhd_rl.keys import OBSERVATION_MODES

    if not isinstance(value, str) or value not in OBSERVATION_MODES:
        raise ValueError(f"{where}: unknown observation mode {value!r}; choose one of {list(OBSERVATION_MODES)}.")
    parts = value.split("+")
    return "image" in parts, "state" in parts
