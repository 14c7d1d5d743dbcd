"""SPEQ's settings checked as a whole (errors name the parameter and the value): ``SPEQ()``, ``load()``, ``learn()``."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from sb3_speq.common.checks import check_choice, check_number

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
    readable = issubclass(buffer_class, ReplayBuffer | DictReplayBuffer) and buffer_class.__name__ != "HerReplayBuffer"
    if values["early_stopping"] is not None and not readable:
        raise ValueError(
            "early_stopping needs SB3's ReplayBuffer or DictReplayBuffer to draw its probe batch from, "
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
    if stopping.lag is not None and scheduled and n_updates <= stopping.lag:
        raise ValueError(
            f"early_stopping.lag ({stopping.lag}) must be below stabilization_steps ({n_updates}): the rule measures "
            "the change over lag updates, so no check of a phase could ever compare"
        )
