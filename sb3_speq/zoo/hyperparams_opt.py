"""Optuna search space for SPEQ in RL Zoo: F and N on log scales, dropout, learning rate, batch size."""

from __future__ import annotations

import contextvars
from typing import Any

import optuna

#: the configured ``policy_kwargs`` of the trial being sampled (set around RL Zoo's objective)
BASE_POLICY_KWARGS: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("BASE_POLICY_KWARGS", default=None)

#: the paper's sweeps: F from 5k to 100k and N up to ~100k on Humanoid; the ranges extend below
#: them so small environments and short budgets can be tuned too
STABILIZATION_FREQ_RANGE = (1_000, 50_000)
STABILIZATION_STEPS_RANGE = (1_000, 150_000)
DROPOUT_RATE_RANGE = (1e-4, 0.2)
LEARNING_RATE_RANGE = (1e-4, 1e-3)
BATCH_SIZES = (64, 128, 256, 512)


def sample_speq_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sample SPEQ hyperparameters (RL Zoo's ``HYPERPARAMS_SAMPLER`` signature).

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused)
    :param n_envs: number of parallel envs (F is kept >= n_envs)
    :param additional_args: RL Zoo's extra arguments (unused)
    :return: keyword arguments for ``SPEQ``
    """
    params = {
        "stabilization_freq": trial.suggest_int("stabilization_freq", *STABILIZATION_FREQ_RANGE, log=True),
        "stabilization_steps": trial.suggest_int("stabilization_steps", *STABILIZATION_STEPS_RANGE, log=True),
        "dropout_rate": trial.suggest_float("dropout_rate", *DROPOUT_RATE_RANGE, log=True),
        "learning_rate": trial.suggest_float("learning_rate", *LEARNING_RATE_RANGE, log=True),
        "batch_size": trial.suggest_categorical("batch_size", BATCH_SIZES),
    }
    hyperparams = convert_speq_params(params)
    hyperparams["stabilization_freq"] = max(hyperparams["stabilization_freq"], n_envs)
    return hyperparams


def convert_speq_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn a trial's parameters into ``SPEQ`` keyword arguments (RL Zoo's ``HYPERPARAMS_CONVERTER``,
    used by ``--trial-id`` to reload a trial).

    :param sampled_params: ``trial.params``
    :return: keyword arguments for ``SPEQ``; ``dropout_rate`` goes into ``policy_kwargs``, merged
        with the configured ones
    """
    hyperparams = dict(sampled_params)
    policy_kwargs = dict(BASE_POLICY_KWARGS.get() or {})
    if "dropout_rate" in hyperparams:
        policy_kwargs["dropout_rate"] = hyperparams.pop("dropout_rate")
    if policy_kwargs:
        hyperparams["policy_kwargs"] = policy_kwargs
    return hyperparams
