"""The SPEQ Optuna sampler and converter."""

from __future__ import annotations

import pytest

optuna = pytest.importorskip("optuna")
pytest.importorskip("rl_zoo3")

from sb3_speq.zoo import register  # noqa: E402
from sb3_speq.zoo.hyperparams_opt import BASE_POLICY_KWARGS, convert_speq_params, sample_speq_params  # noqa: E402


def test_sampler_searches_f_and_n_and_keeps_configured_policy_kwargs() -> None:
    study = optuna.create_study()
    token = BASE_POLICY_KWARGS.set({"net_arch": [64, 64], "dropout_rate": 0.5})
    try:
        params = sample_speq_params(study.ask(), n_actions=1, n_envs=1, additional_args={})
    finally:
        BASE_POLICY_KWARGS.reset(token)
    assert 1_000 <= params["stabilization_freq"] <= 50_000
    assert 1_000 <= params["stabilization_steps"] <= 150_000
    assert params["policy_kwargs"]["net_arch"] == [64, 64]  # kept
    assert params["policy_kwargs"]["dropout_rate"] != 0.5  # sampled
    assert params["batch_size"] in (64, 128, 256, 512)


def test_converter_reloads_a_trial() -> None:
    converted = convert_speq_params({"stabilization_freq": 5000, "stabilization_steps": 20000, "dropout_rate": 0.01})
    assert converted == {"stabilization_freq": 5000, "stabilization_steps": 20000, "policy_kwargs": {"dropout_rate": 0.01}}


def test_register_is_idempotent() -> None:
    import rl_zoo3.hyperparams_opt as zoo_opt
    from rl_zoo3.utils import ALGOS

    register()
    register()
    assert ALGOS["speq"].__name__ == "SPEQ"
    assert zoo_opt.HYPERPARAMS_SAMPLER["speq"] is sample_speq_params


def _sample(experiment: dict, n_trials: int = 20) -> list[dict]:
    from sb3_speq.zoo.hyperparams_opt import EXPERIMENT

    study = optuna.create_study()
    token = EXPERIMENT.set(experiment)
    try:
        return [sample_speq_params(study.ask(), n_actions=1, n_envs=1, additional_args={}) for _ in range(n_trials)]
    finally:
        EXPERIMENT.reset(token)


def test_phase_ranges_scale_with_the_budget() -> None:
    for params in _sample({"n_timesteps": 600, "learning_starts": 100}):
        assert 1 <= params["stabilization_freq"] <= 300  # at least two phases fit in the budget
        assert params["stabilization_steps"] <= 900
    for params in _sample({"n_timesteps": 300_000}, n_trials=5):  # the unscaled ranges
        assert 1_000 <= params["stabilization_freq"] <= 50_000


def test_keys_given_with_params_are_pinned() -> None:
    pinned = {"stabilization_freq", "dropout_rate"}
    for params in _sample({"n_timesteps": 600, "learning_starts": 100, "pinned": pinned}, n_trials=3):
        assert "stabilization_freq" not in params  # RL Zoo then keeps the -params value
        assert "dropout_rate" not in params.get("policy_kwargs", {})
        assert "stabilization_steps" in params


def test_a_trial_without_phases_warns() -> None:
    with pytest.warns(UserWarning, match=r"stabilization_freq=500 with learning_starts=5000 runs no stabilization phase"):
        _sample({"n_timesteps": 600, "learning_starts": 5000, "stabilization_freq": 500, "pinned": {"stabilization_freq"}}, 1)


def test_patience_and_tolerance_are_searched_for_adaptive_phases() -> None:
    configured = {"patience": 10_000, "check_freq": 500}
    for params in _sample({"n_timesteps": 300_000, "early_stopping": configured}, n_trials=5):
        stopping = params["early_stopping"]
        assert 1_000 <= stopping["patience"] <= 30_000 and 0.003 <= stopping["tolerance"] <= 0.05
        assert stopping["check_freq"] == 500  # the configured fields are kept
    for params in _sample({"n_timesteps": 300_000}, n_trials=2):  # fixed-N phases: nothing to search
        assert "early_stopping" not in params
    for params in _sample({"n_timesteps": 300_000, "early_stopping": configured, "pinned": {"early_stopping"}}, 2):
        assert "early_stopping" not in params


def test_the_configured_lag_is_kept() -> None:
    configured = {"patience": 2_000, "check_freq": 1_000, "lag": 10_000}
    for params in _sample({"n_timesteps": 300_000, "early_stopping": configured}, n_trials=5):
        assert params["early_stopping"]["lag"] == 10_000


def test_a_trial_converts_back_to_the_early_stopping_it_ran() -> None:
    params = {"stabilization_freq": 1000, "early_stopping.patience": 2000, "early_stopping.tolerance": 0.01}
    converted = convert_speq_params(params, {"patience": 10_000, "check_freq": 500})
    assert converted == {
        "stabilization_freq": 1000,
        "early_stopping": {"patience": 2000, "check_freq": 500, "tolerance": 0.01},
    }
