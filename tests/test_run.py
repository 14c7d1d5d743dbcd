"""SPEQ runs with every policy, space and option a SB3 user combines it with."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_speq import SPEQ, DropoutEnsembleCritic, MultiInputPolicy, SPEQPolicy
from tests.conftest import DictObsPendulum, tiny_kwargs


def test_aliases_resolve_to_speq_policies() -> None:
    assert SPEQ.policy_aliases["MlpPolicy"] is SPEQPolicy
    assert SPEQ.policy_aliases["MultiInputPolicy"] is MultiInputPolicy


def test_critic_architecture_is_linear_dropout_layernorm_relu() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(policy_kwargs={"net_arch": [32, 16], "dropout_rate": 0.05}))
    critic = model.critic
    assert isinstance(critic, DropoutEnsembleCritic)
    assert critic.n_critics == 2
    assert [tuple(w.shape) for w in critic.weights] == [(2, 4, 32), (2, 32, 16), (2, 16, 1)]
    assert len(critic.ln_weights) == 2  # one LayerNorm per hidden layer, none at the output
    assert critic.dropout_rate == 0.05
    # the actor is SAC's: no dropout or LayerNorm anywhere
    assert all(type(m).__name__ not in ("Dropout", "LayerNorm") for m in model.actor.modules())


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_learn_mlp(impl: str) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", stabilization_impl=impl, **tiny_kwargs())
    model.learn(250)
    assert model.n_stabilization_phases == 2
    assert model.critic_updates_stabilization == 40


def test_learn_multi_input_policy_on_dict_obs() -> None:
    env = DictObsPendulum(gym.make("Pendulum-v1"))
    model = SPEQ("MultiInputPolicy", env, **tiny_kwargs())
    model.learn(250)
    assert model.n_stabilization_phases == 2
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


def test_learn_with_several_envs_and_vec_normalize() -> None:
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=3, seed=0))
    model = SPEQ("MlpPolicy", env, **tiny_kwargs(stabilization_freq=99))
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.n_stabilization_phases == 3


def test_progress_bar_and_verbose_phase_line(capsys: pytest.CaptureFixture[str]) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", verbose=1, **tiny_kwargs())
    model.learn(150, progress_bar=True)
    out = capsys.readouterr().out
    assert "SPEQ stabilization phase 1: 20 critic updates in" in out


@pytest.mark.parametrize(
    "overrides",
    [
        {"optimize_memory_usage": True, "replay_buffer_kwargs": {"handle_timeout_termination": False}},
        {"n_steps": 3},
        {"use_sde": True},
    ],
)
def test_options_without_a_fast_path_fall_back_to_the_reference_update(overrides: dict) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(**overrides))
    model.learn(150)
    assert model.n_stabilization_phases == 1


def test_evaluation_runs_networks_in_eval_mode() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    model.learn(150)
    obs = np.zeros((5, 3), dtype=np.float32)
    first, _ = model.predict(obs, deterministic=True)
    assert not model.actor.training and not model.critic.training
    second, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first, second)
    mean, _ = evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=1)
    assert np.isfinite(mean)
