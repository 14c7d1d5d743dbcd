"""Bad input is refused in __init__ with the parameter's name and the value received."""

from __future__ import annotations

import gymnasium as gym
import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_speq import SPEQ
from tests.conftest import tiny_kwargs


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"stabilization_freq": -1}, r"stabilization_freq must be an integer >= 0, got -1"),
        ({"stabilization_steps": -5}, r"stabilization_steps must be an integer >= 0, got -5"),
        ({"stabilization_steps": 2.5}, r"stabilization_steps must be an integer >= 0, got 2.5"),
        ({"stabilization_freq": True}, r"stabilization_freq must be an integer >= 0, got True"),
        ({"policy_kwargs": {"dropout_rate": 1.0}}, r"policy_kwargs\['dropout_rate'\] must be a number in \[0, 1\), got 1.0"),
        ({"policy_kwargs": {"dropout_rate": -0.1}}, r"policy_kwargs\['dropout_rate'\] must be a number in \[0, 1\), got -0.1"),
        ({"stabilization_impl": "turbo"}, r"stabilization_impl must be one of \('fast', 'reference'\), got 'turbo'"),
        ({"online_compile": "yes"}, r"online_compile must be one of \(True, False, 'auto'\), got 'yes'"),
        ({"actor_q_reduction": "max"}, r"actor_q_reduction must be one of \('mean', 'min'\), got 'max'"),
        ({"policy_delay": 0}, r"policy_delay must be an integer >= 1, got 0"),
        (
            {"n_target_critics": 3},
            r"n_target_critics \(at most policy_kwargs\['n_critics'\]\) must be an integer in \[1, 2\], got 3",
        ),
        ({"tau": -0.5}, r"tau must be a number in \[0, 1\], got -0.5"),
        (
            {"stabilization_freq": 4, "train_freq": 5},
            r"stabilization_freq must be >= train_freq steps x n_envs \(5 x 1\), got 4",
        ),
    ],
)
def test_bad_parameters(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(**overrides))


def test_f_smaller_than_one_step_of_all_envs() -> None:
    env = make_vec_env("Pendulum-v1", n_envs=4)
    with pytest.raises(ValueError, match=r"train_freq steps x n_envs \(1 x 4\), got 3"):
        SPEQ("MlpPolicy", env, **tiny_kwargs(stabilization_freq=3))


def test_discrete_action_space() -> None:
    with pytest.raises(ValueError, match=r"env: SPEQ needs a continuous \(Box\) action space, got Discrete\(2\)"):
        SPEQ("MlpPolicy", gym.make("CartPole-v1"), **tiny_kwargs())


def test_discrete_action_space_from_env_id() -> None:
    with pytest.raises(ValueError, match=r"env: SPEQ needs a continuous \(Box\) action space"):
        SPEQ("MlpPolicy", "CartPole-v1", **tiny_kwargs())


def test_bad_dropout_method() -> None:
    with pytest.raises(ValueError, match=r"policy_kwargs\['dropout_method'\] must be one of"):
        SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(policy_kwargs={"dropout_method": "fancy"}))
