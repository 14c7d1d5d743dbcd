"""Argument checks with errors that name the parameter and the value, shared by ``SPEQ()`` and ``SPEQ.load()``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


def check_number(
    name: str, value: Any, low: float, high: float = math.inf, integer: bool = False, open_low: bool = False
) -> None:
    """
    Raise ``ValueError`` unless ``value`` is a number (an integer if ``integer``) in ``[low, high]``,
    or ``(low, high]`` if ``open_low``; a ``bool`` is not a number here.
    """
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    number = isinstance(value, kinds) and not isinstance(value, bool)
    if number and (value > low if open_low else value >= low) and value <= high:
        return
    what = "an integer" if integer else "a number"
    bounds = f">= {low:g}" if high == math.inf else f"in {'(' if open_low else '['}{low:g}, {high:g}]"
    raise ValueError(f"{name} must be {what} {bounds}, got {value!r}")


def check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``choices`` (``True`` is not ``1`` here)."""
    if not any(value is c or (type(value) is type(c) and value == c) for c in choices):
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
