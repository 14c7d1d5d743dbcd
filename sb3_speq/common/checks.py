"""
Argument checks whose errors name the parameter and the value, shared by SPEQ, its presets and its RL Zoo plugin,
and the errors of a loss that is not finite.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np


class NonFiniteLossError(RuntimeError):
    """A critic loss (or the convergence rule's change) became NaN or infinite; training stopped before stepping on it."""


class NonFiniteLoss(Exception):
    """
    A loss is NaN or infinite (raised before any optimizer step on it), its message saying which and where
    (``"critic loss is nan at update 3 of 600"``); ``train()`` and ``stabilize()`` raise it to the user as
    :class:`NonFiniteLossError`, with where in training.
    """


def check_number(
    name: str,
    value: Any,
    low: float,
    high: float = math.inf,
    integer: bool = False,
    open_low: bool = False,
    open_high: bool = False,
) -> None:
    """
    Raise ``ValueError`` unless ``value`` is a number (an integer if ``integer``) in ``[low, high]``, the
    bound left out if ``open_low`` or ``open_high``; a ``bool`` is not a number here.
    """
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if isinstance(value, kinds) and not isinstance(value, bool):
        above = value > low if open_low else value >= low
        below = value < high if open_high else value <= high
        if above and below:
            return
    what = "an integer" if integer else "a number"
    if high == math.inf:
        bounds = f"> {low:g}" if open_low else f">= {low:g}"
    else:
        bounds = f"in {'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    raise ValueError(f"{name} must be {what} {bounds}, got {value!r}")


def check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``choices`` (``True`` is not ``1`` here)."""
    if not any(value is c or (type(value) is type(c) and value == c) for c in choices):
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


#: SB3 off-policy arguments that SB3's SAC and sb3-contrib's CrossQ take unchecked, with their bounds
SHARED_NUMBERS: dict[str, tuple[float, float, bool]] = {
    "batch_size": (1, math.inf, True),
    "learning_starts": (0, math.inf, True),
    "buffer_size": (1, math.inf, True),
    "policy_delay": (1, math.inf, True),
    "gamma": (0.0, 1.0, False),
    "tau": (0.0, 1.0, False),
}


def check_shared(values: dict[str, Any]) -> None:
    """
    Check the arguments in ``values`` that SB3's SAC and CrossQ would take unchecked (a ``batch_size`` of 0 trains
    on empty batches): ``ValueError`` names the first bad one; absent arguments keep their defaults.
    """
    for name, (low, high, integer) in SHARED_NUMBERS.items():
        if name in values:
            check_number(name, values[name], low, high, integer=integer)
    steps = values.get("gradient_steps", 1)
    if steps != -1:  # -1: as many updates as env steps in the rollout (SB3)
        check_number("gradient_steps (or -1)", steps, 1, integer=True)


def init_arguments(cls: type) -> set[str]:
    """
    The named arguments of ``cls``'s constructor: over its MRO, up to the first ``__init__`` that takes no
    ``**kwargs`` (a subclass that adds one argument and passes the rest on takes SPEQ's too).
    """
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        parameters = inspect.signature(vars(klass)["__init__"]).parameters.values()
        names |= {p.name for p in parameters if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)}
        if all(p.kind is not p.VAR_KEYWORD for p in parameters):
            break
    return names - {"self"}
