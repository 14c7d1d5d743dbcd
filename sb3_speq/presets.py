"""
Every system of the paper as a configuration of one engine (SB3's SAC, or SPEQ's), sb3-contrib's CrossQ as the
rival an SB3 user already has, and the gradient steps each makes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sb3_contrib import CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import GymEnv

from sb3_speq.common.checks import check_shared
from sb3_speq.common.early_stopping import EarlyStopping
from sb3_speq.common.schedule import LEARNING_STARTS, STABILIZATION_FREQ, STABILIZATION_STEPS, phases_due
from sb3_speq.crossq import SPEQCrossQ
from sb3_speq.speq.speq import SPEQ

#: per-environment settings: the MBPO target entropies of the authors' code, and the dropout rates of
#: DroQ's codebase (the paper names no rate; the authors' later code uses Hopper 1e-3, the rest equal)
ENV_SETTINGS: dict[str, dict[str, float]] = {
    "Hopper-v5": {"target_entropy": -1.0, "dropout_rate": 1e-4},
    "Walker2d-v5": {"target_entropy": -3.0, "dropout_rate": 5e-3},
    "Ant-v5": {"target_entropy": -4.0, "dropout_rate": 1e-2},
    "Humanoid-v5": {"target_entropy": -2.0, "dropout_rate": 1e-1},
}

#: the class each preset's ``algo`` names: every system runs through its own maintained code
ENGINES: dict[str, type[OffPolicyAlgorithm]] = {"sac": SAC, "crossq": CrossQ, "speq": SPEQ, "speq_crossq": SPEQCrossQ}
#: the engines whose models run SPEQ's phases (F and N, scaled with the rest)
PHASED = ("speq", "speq_crossq")

#: RedQ's reference code: an ensemble of 10 plain critics, target minimum over a random subset of 2
_REDQ = {"n_critics": 10, "dropout_rate": 0.0, "layer_norm": False}
_PLAIN = {"dropout_rate": 0.0, "layer_norm": False}
_NO_PHASES = {"stabilization_freq": 0}
#: CrossQ with critics at SAC's width, with and without the phases
_CROSSQ_SMALL = {"net_arch": {"pi": [256, 256], "qf": [256, 256]}}


@dataclass(frozen=True)
class Preset:
    """
    One system: ``algo`` a key of :data:`ENGINES` (SB3's SAC, sb3-contrib's CrossQ or this engine), its
    constructor ``kwargs`` and ``policy_kwargs``, whether it takes ``ENV_SETTINGS``' dropout rate and target entropy, an
    ``exploration_noise`` for ``exploration="mean"``, and ``early_stopping``'s fields (its update counts at scale 1).
    """

    name: str
    description: str
    algo: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    env_dropout: bool = False
    env_target_entropy: bool = True
    exploration_noise: float | None = None
    early_stopping: dict[str, Any] | None = None


def _droq(utd: int, name: str | None = None) -> Preset:
    return Preset(
        name or f"droq_utd{utd}",
        f"DroQ: dropout + LayerNorm critics, UTD {utd}, actor and alpha once per env step",
        "speq",
        {**_NO_PHASES, "gradient_steps": utd, "policy_delay": utd},
        env_dropout=True,
    )


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [
        Preset("sac", "SAC at UTD 1 (SB3's SAC)", "sac"),
        _droq(20, "droq"),
        *(_droq(utd) for utd in (2, 3, 9, 20)),  # the Figure 4 sweep; droq_utd20 is droq
        Preset(
            "redq",
            "RedQ: 10 plain critics, target from a random 2, UTD 20, actor once per env step",
            "speq",
            {**_NO_PHASES, "gradient_steps": 20, "policy_delay": 20, "n_target_critics": 2},
            _REDQ,
        ),
        # the SMR reference code: target entropy -|A|, mean action + N(0, 0.1 max_action) exploration
        Preset(
            "smr_sac",
            "SMR-SAC: each sampled batch reused M = 10 times",
            "speq",
            {**_NO_PHASES, "sample_reuse": 10, "actor_q_reduction": "min"},
            _PLAIN,
            env_target_entropy=False,
            exploration_noise=0.1,
        ),
        Preset(
            "smr_redq",
            "SMR-RedQ: RedQ with each batch reused M = 5 times",
            "speq",
            {**_NO_PHASES, "gradient_steps": 20, "policy_delay": 20, "n_target_critics": 2, "sample_reuse": 5},
            _REDQ,
            env_target_entropy=False,
            exploration_noise=0.1,
        ),
        # sb3-contrib's CrossQ with the library's defaults (critic [1024, 1024], actor [256, 256], lr 1e-3, Adam
        # betas (0.5, 0.999), policy delay 3, BatchRenorm, target entropy -|A|), but the harness's 5,000 random steps
        Preset(
            "crossq",
            "CrossQ (sb3-contrib's defaults): BatchRenorm critics, no targets, UTD 1",
            "crossq",
            env_target_entropy=False,
        ),
        Preset(
            "crossq_small",
            "CrossQ with critics [256, 256], at SAC's width",
            "crossq",
            policy_kwargs=_CROSSQ_SMALL,
            env_target_entropy=False,
        ),
        Preset(
            "speq_crossq",
            "CrossQ with critics [256, 256] and SPEQ's phases: N critic updates every F env steps, CrossQ's loss",
            "speq_crossq",
            policy_kwargs=_CROSSQ_SMALL,
            env_target_entropy=False,
        ),
        Preset("speq", "SPEQ: UTD 1 + a phase of N critic updates every F env steps", "speq", env_dropout=True),
        Preset(
            "speq_no_phases",
            "SPEQ's critics and actor loss at UTD 1, no phases (the control for what phases add)",
            "speq",
            _NO_PHASES,
            env_dropout=True,
        ),
        # the setting benchmarks/convergence_study.py chose (docs/adaptive.md): the fewest mean updates of
        # those that stop at or after the return's plateau at all six checkpoints of the offline study
        Preset(
            "speq_converged",
            "SPEQ whose phases stop once the critics' values have converged (N is the maximum)",
            "speq",
            env_dropout=True,
            early_stopping={"tolerance": 0.01, "patience": 2_000, "check_freq": 1_000, "lag": 10_000},
        ),
        Preset("speq_no_dropout", "ablation: SPEQ without dropout", "speq", policy_kwargs={"dropout_rate": 0.0}),
        Preset("speq_ensemble", "ablation: a RedQ-style ensemble instead of dropout", "speq", {"n_target_critics": 2}, _REDQ),
        Preset(
            "speq_policy_too",
            "ablation: the policy is updated in phases too",
            "speq",
            {"stabilization_updates": "critic_actor"},
            env_dropout=True,
        ),
        Preset(
            "speq_policy_only",
            "ablation: only the policy is updated in phases",
            "speq",
            {"stabilization_updates": "actor"},
            env_dropout=True,
        ),
    ]
}


def scaled_defaults(algo: str, scale: float = 1.0) -> dict[str, int]:
    """The paper's random steps and, for ``algo="speq"``, its F and N (SPEQ's defaults), times ``scale``, at least 1."""
    values = {"learning_starts": LEARNING_STARTS}
    if algo in PHASED:
        values.update(stabilization_freq=STABILIZATION_FREQ, stabilization_steps=STABILIZATION_STEPS)
    return {name: max(int(value * scale), 1) for name, value in values.items()}


def _scaled_stopping(settings: dict[str, Any], scale: float, override: dict[str, Any]) -> dict[str, Any]:
    """
    A preset's early stopping at ``scale`` with the user's ``override`` over it: its update counts shrink with N.
    A preset's ``lag`` is a number of updates (10,000 at scale 1), whatever the ``check_freq``: rounded to the
    nearest multiple of the check interval in effect (at least one), unless the override sets ``lag`` itself.
    """
    scaled = {"check_freq": EarlyStopping.check_freq, **settings}
    for name in ("patience", "check_freq", "min_steps"):
        if name in scaled:
            scaled[name] = max(int(scaled[name] * scale), 1 if name != "min_steps" else 0)
    merged = {**scaled, **override}
    check_freq = merged["check_freq"]
    if settings.get("lag") is not None and "lag" not in override and isinstance(check_freq, int) and check_freq >= 1:
        merged["lag"] = max(round(settings["lag"] * scale / check_freq), 1) * check_freq
    return merged


def _preset_kwargs(spec: Preset, env_settings: dict[str, Any], scale: float, overrides: dict[str, Any]) -> dict[str, Any]:
    """The constructor arguments of ``spec`` on an env with ``env_settings``, ``overrides`` over them (consumed)."""
    kwargs: dict[str, Any] = scaled_defaults(spec.algo, scale)
    if "target_entropy" in env_settings and spec.env_target_entropy:
        kwargs["target_entropy"] = env_settings["target_entropy"]
    policy_kwargs = dict(spec.policy_kwargs)
    if spec.env_dropout and "dropout_rate" in env_settings:
        policy_kwargs["dropout_rate"] = env_settings["dropout_rate"]
    kwargs.update(spec.kwargs)
    if spec.early_stopping is not None:
        override = overrides.pop("early_stopping", {})
        kwargs["early_stopping"] = (
            _scaled_stopping(spec.early_stopping, scale, override) if isinstance(override, dict) else override
        )
    if spec.exploration_noise is not None:
        kwargs["exploration"] = "mean"
    if policy_kwargs and isinstance(overrides.get("policy_kwargs", {}), dict):
        kwargs["policy_kwargs"] = {**policy_kwargs, **overrides.pop("policy_kwargs", {})}
    kwargs.update(overrides)
    return kwargs


def make_model(
    preset: str, env: GymEnv | str, env_id: str | None = None, scale: float = 1.0, **overrides: Any
) -> OffPolicyAlgorithm:
    """
    A preset's SB3 ``SAC``, sb3-contrib's ``CrossQ`` or ``SPEQ`` with the paper's settings (5,000 random steps,
    F = 10k, N = 75k, the env's target entropy and dropout rate).

    :param preset: a key of :data:`PRESETS`
    :param env: the environment or its id
    :param env_id: id used to look up ``ENV_SETTINGS`` when ``env`` is an object
    :param scale: shrinks random steps, F and N together (CPU-sized runs)
    :param overrides: constructor arguments over the preset's (``policy_kwargs``, ``early_stopping`` merged)
    """
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"scale must be in (0, 1], got {scale!r}")
    # the model may write into the dicts it is given (SB3 adds use_sde to policy_kwargs): copy the caller's
    overrides = {k: dict(v) if isinstance(v, dict) else v for k, v in overrides.items()}
    spec = PRESETS[preset]
    kwargs = _preset_kwargs(spec, ENV_SETTINGS.get(env_id or (env if isinstance(env, str) else ""), {}), scale, overrides)
    check_shared(kwargs)  # SPEQ checks these itself; SAC and CrossQ would train on them
    model = ENGINES[spec.algo]("MlpPolicy", env, **kwargs)
    if spec.exploration_noise is not None and model.action_noise is None:
        dim = get_action_dim(model.action_space)
        model.action_noise = NormalActionNoise(np.zeros(dim), spec.exploration_noise * np.ones(dim))
    return model


@dataclass(frozen=True)
class GradientCount:
    """Updates a configuration makes; ``total`` counts each update of each network once."""

    critic_updates: int
    actor_updates: int
    n_critics: int

    @property
    def total(self) -> int:
        return self.n_critics * self.critic_updates + self.actor_updates


def dry_count(preset: str, env_steps: int, learning_starts: int = 0, scale: float = 1.0, **overrides: Any) -> GradientCount:
    """
    The gradient steps a preset makes in ``env_steps`` without running it (at most, for the presets that stop
    phases early), counted as Table 1 does from the first env step (``learning_starts=0``); ``scale``,
    ``overrides``: :func:`make_model`.
    """
    spec = PRESETS[preset]
    kw = {**spec.kwargs, **overrides}
    n_critics = int(spec.policy_kwargs.get("n_critics", 2))
    online_steps = max(env_steps - learning_starts, 0)
    critic_online = online_steps * int(kw.get("gradient_steps", 1)) * int(kw.get("sample_reuse", 1))
    actor = critic_online // int(kw.get("policy_delay", 3 if spec.algo in ("crossq", "speq_crossq") else 1))
    critic_phase = 0
    if spec.algo in PHASED:
        defaults = scaled_defaults("speq", scale)
        freq = int(kw.get("stabilization_freq", defaults["stabilization_freq"]))
        n_updates = int(kw.get("stabilization_steps", defaults["stabilization_steps"]))
        phases = phases_due(env_steps, freq, learning_starts, n_updates)
        mode = kw.get("stabilization_updates", "critic")
        critic_phase = phases * n_updates if mode != "actor" else 0
        actor += phases * n_updates if mode != "critic" else 0
    return GradientCount(critic_online + critic_phase, actor, n_critics)


def model_gradient_count(model: OffPolicyAlgorithm) -> GradientCount:
    """
    The updates a trained model really made (SB3's SAC: one critic and one actor update per step; CrossQ: an
    actor update every ``policy_delay`` critic updates).
    """
    if isinstance(model, SPEQ | SPEQCrossQ):
        return GradientCount(model.critic_updates, model.actor_updates, model.critic.n_critics)
    if isinstance(model, CrossQ):
        return GradientCount(model._n_updates, model._n_updates // model.policy_delay, model.critic.n_critics)
    return GradientCount(model._n_updates, model._n_updates, 2)
