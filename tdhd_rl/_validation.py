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
