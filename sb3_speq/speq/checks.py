"""Argument checks with errors that name the parameter and the value, shared by ``SPEQ()`` and ``SPEQ.load()``."""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

#: SPEQ's integer arguments and their minimum
INTEGERS = {
    "stabilization_freq": 0,
    "stabilization_steps": 0,
    "policy_delay": 1,
    "sample_reuse": 1,
    "batch_size": 1,
    "learning_starts": 0,
}
#: SPEQ's arguments with a fixed set of values
CHOICES: dict[str, tuple[Any, ...]] = {
    "stabilization_impl": ("fast", "reference"),
    "stabilization_compile": (True, False, "auto"),
    "online_compile": (True, False, "auto"),
    "stabilization_updates": ("critic", "critic_actor", "actor"),
    "actor_q_reduction": ("mean", "min"),
    "exploration": ("sample", "mean"),
}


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


def check_settings(values: dict[str, Any], policy_base: type) -> None:
    """
    Check a SPEQ model's settings (its attributes, ``early_stopping`` parsed): ``ValueError`` names the first bad
    one; ``policy_base``: the class its policy must derive from (SPEQ's, with the dropout critics).
    """
    policy = values["policy_class"]
    if not issubclass(policy, policy_base):
        raise ValueError(
            f"policy must be one of ['CnnPolicy', 'MlpPolicy', 'MultiInputPolicy'] or a SPEQPolicy subclass, got "
            f"{policy.__name__}: SPEQ needs its dropout critics. A SAC checkpoint cannot be loaded as SPEQ; load it "
            "with SAC.load(), or train SPEQ from scratch"
        )
    for name, low in INTEGERS.items():
        check_number(name, values[name], low, integer=True)
    for name, choices in CHOICES.items():
        check_choice(name, values[name], choices)
    check_number("tau", values["tau"], 0.0, 1.0)
    if values["n_target_critics"] is not None:
        n_critics = (values["policy_kwargs"] or {}).get("n_critics", 2)
        name = "n_target_critics (at most policy_kwargs['n_critics'])"
        check_number(name, values["n_target_critics"], 1, n_critics, integer=True)
    check_stop_rule(values)
    buffer_class = values["replay_buffer_class"] or ReplayBuffer
    held_out = issubclass(buffer_class, ReplayBuffer | DictReplayBuffer) and buffer_class.__name__ != "HerReplayBuffer"
    if values["early_stopping"] is not None and not held_out:
        raise ValueError(
            "early_stopping needs SB3's ReplayBuffer or DictReplayBuffer to hold out a validation set, "
            f"got replay_buffer_class={buffer_class.__name__}"
        )


def check_stop_rule(values: dict[str, Any]) -> None:
    """The stop rule (``early_stopping``, parsed) against the phase it would stop: a frozen actor, a lag within N."""
    stopping = values["early_stopping"]
    if stopping is None:
        return
    if values["stabilization_updates"] != "critic":
        raise ValueError(
            "early_stopping needs stabilization_updates='critic': the stop rule measures the critics settling against "
            f"a frozen policy, got stabilization_updates={values['stabilization_updates']!r}"
        )
    n_updates = values["stabilization_steps"]
    scheduled = values["stabilization_freq"] > 0 and n_updates > 0  # phases by hand (stabilize(n)) take their own n
    if stopping.metric == "converged" and stopping.lag is not None and scheduled and n_updates <= stopping.lag:
        raise ValueError(
            f"early_stopping.lag ({stopping.lag}) must be below stabilization_steps ({n_updates}): the rule measures "
            "the change over lag updates, so no check of a phase could ever compare"
        )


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
