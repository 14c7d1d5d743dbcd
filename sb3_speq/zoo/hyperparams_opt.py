"""Optuna search space for SPEQ in RL Zoo: F and N on log scales, dropout, learning rate, batch size."""

from __future__ import annotations

import contextvars
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import optuna

from sb3_speq.common.schedule import LEARNING_STARTS

#: the configured ``policy_kwargs`` of the trial being sampled (set around RL Zoo's objective)
BASE_POLICY_KWARGS: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("BASE_POLICY_KWARGS", default=None)
#: the trial's ``n_timesteps``, ``learning_starts``, ``early_stopping`` and the keys pinned with ``-params``
EXPERIMENT: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("EXPERIMENT", default=None)


@contextmanager
def sampling(policy_kwargs: dict[str, Any] | None, experiment: dict[str, Any] | None = None) -> Iterator[None]:
    """The configured ``policy_kwargs`` and the experiment, set around RL Zoo's objective or a trial's reload."""
    tokens = BASE_POLICY_KWARGS.set(policy_kwargs), EXPERIMENT.set(experiment)
    try:
        yield
    finally:
        BASE_POLICY_KWARGS.reset(tokens[0])
        EXPERIMENT.reset(tokens[1])


#: the paper swept F from 5k to 100k and N up to ~100k; these extend below, for short budgets
STABILIZATION_FREQ_RANGE = (1_000, 50_000)
STABILIZATION_STEPS_RANGE = (1_000, 150_000)
DROPOUT_RATE_RANGE = (1e-4, 0.2)
LEARNING_RATE_RANGE = (1e-4, 1e-3)
BATCH_SIZES = (64, 128, 256, 512)
#: the convergence rule's patience (scaled with the budget like N), when it is configured, and its tolerance
#: (its study swept 0.005 to 0.05)
PATIENCE_RANGE = (1_000, 30_000)
TOLERANCE_RANGE = (0.003, 0.05)


def phase_ranges(n_timesteps: int | None, n_envs: int = 1) -> tuple[tuple[int, int], tuple[int, int]]:
    """
    ``(F_low, F_high), (N_low, N_high)`` for ``n_timesteps`` env steps (``None``: unscaled): F up to half the budget,
    F >= ``n_envs``, both shrunk by the same factor below 100k (the paper's ratio of N to F stays inside).
    """
    (f_low, f_high), (n_low, n_high) = STABILIZATION_FREQ_RANGE, STABILIZATION_STEPS_RANGE
    if n_timesteps is None or n_timesteps <= 0:
        return (max(f_low, n_envs), max(f_high, n_envs)), (n_low, n_high)
    scale = min(1.0, n_timesteps / (2 * f_high))
    f_high = max(int(f_high * scale), n_envs, 1)
    f_low = min(max(int(f_low * scale), n_envs, 1), f_high)
    return (f_low, f_high), (max(int(n_low * scale), 1), max(int(n_high * scale), 1))


def sample_speq_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    SPEQ arguments for an Optuna trial (RL Zoo's ``HYPERPARAMS_SAMPLER``): F, N, dropout, learning rate, batch size
    and, with ``early_stopping`` configured, the convergence rule's ``early_stopping.patience`` and
    ``early_stopping.tolerance``; not the ``-params`` keys.
    """
    experiment = EXPERIMENT.get() or {}
    pinned: set[str] = set(experiment.get("pinned", ()))
    n_timesteps = experiment.get("n_timesteps")
    freq_range, steps_range = phase_ranges(n_timesteps, n_envs)
    ints = {"stabilization_freq": freq_range, "stabilization_steps": steps_range}
    floats = {"dropout_rate": DROPOUT_RATE_RANGE, "learning_rate": LEARNING_RATE_RANGE}
    params: dict[str, Any] = {k: trial.suggest_int(k, *r, log=True) for k, r in ints.items() if k not in pinned}
    params.update({k: trial.suggest_float(k, *r, log=True) for k, r in floats.items() if k not in pinned})
    if "batch_size" not in pinned:
        params["batch_size"] = trial.suggest_categorical("batch_size", BATCH_SIZES)
    stopping = experiment.get("early_stopping")
    if stopping is not None and "early_stopping" not in pinned:  # adaptive phases: what the configured rule reads
        scale = steps_range[1] / STABILIZATION_STEPS_RANGE[1]
        low, high = (max(int(v * scale), 1) for v in PATIENCE_RANGE)
        params["early_stopping.patience"] = trial.suggest_int("early_stopping.patience", low, high, log=True)
        params["early_stopping.tolerance"] = trial.suggest_float("early_stopping.tolerance", *TOLERANCE_RANGE, log=True)
    hyperparams = convert_speq_params(params, experiment.get("early_stopping"))
    if "stabilization_freq" in hyperparams:
        hyperparams["stabilization_freq"] = max(hyperparams["stabilization_freq"], n_envs)
    freq = hyperparams.get("stabilization_freq", experiment.get("stabilization_freq"))
    learning_starts = int(experiment.get("learning_starts", LEARNING_STARTS))
    if n_timesteps and freq and freq > 0 and n_timesteps // freq * freq < max(learning_starts, freq):
        warnings.warn(
            f"SPEQ trial {trial.number}: stabilization_freq={freq} with learning_starts={learning_starts} runs no "
            f"stabilization phase in n_timesteps={n_timesteps}: the trial tunes SAC with dropout critics, not SPEQ"
        )
    return hyperparams


def convert_speq_params(sampled_params: dict[str, Any], early_stopping: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    ``SPEQ`` keyword arguments from ``trial.params`` (RL Zoo's ``HYPERPARAMS_CONVERTER``, for ``--trial-id``):
    ``dropout_rate`` merged into the configured ``policy_kwargs``, ``early_stopping.<field>`` into ``early_stopping``.
    """
    hyperparams = {k: v for k, v in sampled_params.items() if not k.startswith("early_stopping.")}
    sampled_stopping = {k.split(".", 1)[1]: v for k, v in sampled_params.items() if k.startswith("early_stopping.")}
    if sampled_stopping:
        hyperparams["early_stopping"] = {**(early_stopping or {}), **sampled_stopping}
    policy_kwargs = dict(BASE_POLICY_KWARGS.get() or {})
    if "dropout_rate" in hyperparams:
        policy_kwargs["dropout_rate"] = hyperparams.pop("dropout_rate")
    if policy_kwargs:
        hyperparams["policy_kwargs"] = policy_kwargs
    return hyperparams
