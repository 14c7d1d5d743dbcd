"""The drop-in behaviour: SPEQ where SB3 users have SAC (its policies, tau, image and mean-action exploration, SAC refused)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.sac.policies import SACPolicy

from sb3_speq import SPEQ
from tests.conftest import tiny_kwargs


def test_sac_policy_and_sac_checkpoint_are_refused_with_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"policy must be one of .* or a SPEQPolicy subclass, got SACPolicy"):
        SPEQ(SACPolicy, "Pendulum-v1")
    SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, policy_kwargs={"net_arch": [16]}).learn(20).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"SAC checkpoint cannot be loaded as SPEQ; load it with SAC.load"):
        SPEQ.load(tmp_path / "sac")


def test_tau_zero_is_accepted_and_freezes_the_targets() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(tau=0.0))
    target = [p.clone() for p in model.critic_target.parameters()]
    model.learn(200)
    assert model.n_stabilization_phases == 2
    assert all(th.equal(a, b) for a, b in zip(target, model.critic_target.parameters()))


@pytest.mark.parametrize("tau", ["0.005", -0.1, 1.5, True])
def test_bad_tau_is_a_value_error(tau: object) -> None:
    with pytest.raises(ValueError, match=r"tau must be a number in \[0, 1\], got"):
        SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(tau=tau))


def test_cnn_policy_trains_from_pixels() -> None:
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=False, action_dim=2)
    model = SPEQ("CnnPolicy", env, buffer_size=500, **tiny_kwargs(learning_starts=30, stabilization_freq=60, policy_kwargs={}))
    assert type(model.critic.features_extractor).__name__ == "NatureCNN"
    model.learn(130)
    assert model.n_stabilization_phases == 2
    assert model.critic_updates_stabilization == 2 * 20
    assert model.predict(env.observation_space.sample(), deterministic=True)[0].shape == env.action_space.shape


def test_mean_exploration_is_the_deterministic_action_plus_clipped_noise() -> None:
    env = gym.make("Pendulum-v1")
    model = SPEQ("MlpPolicy", env, exploration="mean", **tiny_kwargs(learning_starts=10, stabilization_freq=0))
    model.learn(20)
    obs = model._last_obs
    assert obs is not None
    action, buffer_action = model._sample_action(learning_starts=0, n_envs=1)
    deterministic, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, deterministic, rtol=1e-6)
    noisy = [model._sample_action(0, lambda: np.array([5.0]), 1)[1] for _ in range(3)]
    assert all(np.all(b == 1.0) for b in noisy)  # noise added, then clipped to the action bounds
    with pytest.raises(ValueError, match=r"exploration must be one of \('sample', 'mean'\), got 'greedy'"):
        SPEQ("MlpPolicy", env, exploration="greedy")
    del buffer_action
