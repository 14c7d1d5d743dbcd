"""SPEQ used the way SB3 users use SAC: each case an SB3 user hit, with the behaviour they rely on."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.sac.policies import SACPolicy

from sb3_speq import SPEQ
from sb3_speq.presets import make_model
from sb3_speq.speq import fast_phase, phase
from tests.conftest import tiny_kwargs


def _trained(tmp_path: Path) -> tuple[Path, Path]:
    model = SPEQ(
        "MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=100, stabilization_freq=200, stabilization_steps=50)
    )
    model.learn(300)
    model.save(tmp_path / "a")
    model.save_replay_buffer(tmp_path / "rb")
    return tmp_path / "a.zip", tmp_path / "rb.pkl"


def _owns_storage(model: SPEQ) -> bool:
    """Every critic and target parameter in its own storage (no view into a shared stack)."""
    pointers = [p.untyped_storage().data_ptr() for m in (model.critic, model.critic_target) for p in m.parameters()]
    return len(set(pointers)) == len(pointers) and all(
        p.data._base is None for m in (model.critic, model.critic_target) for p in m.parameters()
    )


# ------------------------------------------------------------------------------ crashes and state


def test_stabilize_on_a_loaded_model_without_learn(tmp_path: Path) -> None:
    path, buffer = _trained(tmp_path)
    model = SPEQ.load(path)
    model.load_replay_buffer(buffer)
    phases, updates = model.n_stabilization_phases, model.critic_updates_stabilization
    stats = model.stabilize(10)
    assert stats["updates"] == 10
    assert model.n_stabilization_phases == phases + 1
    assert model.critic_updates_stabilization == updates + 10


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_interrupted_phase_counts_every_applied_update(impl: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, stabilization_impl=impl))
    model.learn(100)
    before = model.critic_updates_stabilization, model.total_gradient_steps
    calls = []
    target = (fast_phase.FastStabilization, "update") if impl == "fast" else (phase, "reference_update")
    original = getattr(*target)

    def interrupted(*args, **kwargs):  # type: ignore[no-untyped-def]
        if len(calls) == 777:
            raise KeyboardInterrupt
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(*target, interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.stabilize(1_000)
    assert model.critic_updates_stabilization == before[0] + 777
    assert model.total_gradient_steps == before[1] + 2 * 777
    assert model.n_stabilization_phases == 0  # an interrupted phase is not a finished one
    assert _owns_storage(model)


def test_failed_phase_setup_leaves_the_model_as_it_was(monkeypatch: pytest.MonkeyPatch) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0))
    model.learn(100)
    state = {k: v.clone() for k, v in model.policy.state_dict().items()}
    monkeypatch.setitem(sys.modules, "tqdm.rich", None)  # as if rich were not installed
    with pytest.raises(ImportError):
        model.stabilize(20, progress_bar=True)
    assert _owns_storage(model)
    assert all(th.equal(state[k], v) for k, v in model.policy.state_dict().items())
    assert model.n_stabilization_phases == 0 and model.critic_updates_stabilization == 0
    monkeypatch.undo()
    model.learn(100, reset_num_timesteps=False)  # and it trains on


def test_sac_policy_and_sac_checkpoint_are_refused_with_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"policy must be one of .* or a SPEQPolicy subclass, got SACPolicy"):
        SPEQ(SACPolicy, "Pendulum-v1")
    SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, policy_kwargs={"net_arch": [16]}).learn(20).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"SAC checkpoint cannot be loaded as SPEQ; load it with SAC.load"):
        SPEQ.load(tmp_path / "sac")


# ------------------------------------------------------------------------------ phases not lost


def test_load_with_an_env_checks_the_saved_schedule(tmp_path: Path) -> None:
    SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=3)).save(tmp_path / "f3")
    with pytest.raises(ValueError, match=r"train_freq steps x n_envs \(1 x 4\), got 3"):
        SPEQ.load(tmp_path / "f3", env=make_vec_env("Pendulum-v1", n_envs=4))


def test_every_multiple_of_f_crossed_runs_a_phase() -> None:
    # F = 5 with 5 envs, set under the model after its construction: each step crosses one multiple of F
    # (a smaller F, which a step would cross several times, is refused by learn() as by the constructor)
    model = SPEQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=5), **tiny_kwargs(stabilization_freq=100))
    model.stabilization_freq, model.stabilization_steps = 5, 1
    model.learn(100)
    assert model.num_timesteps == 100
    assert model.n_stabilization_phases == len([k for k in range(1, 21) if 5 * k >= model.learning_starts])


class StopAt(BaseCallback):
    def __init__(self, timestep: int):
        super().__init__()
        self.timestep = timestep

    def _on_step(self) -> bool:
        return self.num_timesteps < self.timestep


def test_callback_stopping_at_a_boundary_keeps_the_phase(tmp_path: Path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    model.learn(300, callback=StopAt(200))
    assert model.num_timesteps == 200
    assert (model.n_stabilization_phases, model.pending_stabilization_phases) == (1, 1)
    model.save(tmp_path / "stopped")
    model.save_replay_buffer(tmp_path / "rb")
    loaded = SPEQ.load(tmp_path / "stopped", env=model.get_env())
    loaded.load_replay_buffer(tmp_path / "rb")
    assert loaded.pending_stabilization_phases == 1
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.n_stabilization_phases == 3  # the one at 200, then 300
    assert loaded.critic_updates_stabilization == 3 * 20
    # a new run (reset_num_timesteps=True, as RL Zoo's -i) counts from step 0 and first runs the phase owed
    model.learn(50)
    assert model.n_stabilization_phases == 2 and model.pending_stabilization_phases == 0


def test_stabilize_zero_is_not_a_phase() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0))
    model.learn(60)
    stats = model.stabilize(0)
    assert stats["updates"] == 0
    assert model.n_stabilization_phases == 0 and model.critic_updates_stabilization == 0


# ------------------------------------------------------------------------------------ SAC parity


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


def test_class_defaults_are_generic_and_per_env_settings_come_from_presets() -> None:
    plain = SPEQ("MlpPolicy", "Hopper-v5")
    paper = make_model("speq", "Hopper-v5")
    assert (plain.learning_starts, plain.stabilization_freq, plain.stabilization_steps) == (5_000, 10_000, 75_000)
    assert plain.target_entropy == -3.0 and plain.critic.dropout_rate == 0.01  # SB3's -dim(A), a generic rate
    assert paper.target_entropy == -1.0 and paper.critic.dropout_rate == 1e-4  # MBPO's entropy, DroQ's table


# ------------------------------------------------------------------------------------ SMR presets


def test_smr_presets_follow_the_smr_reference_code() -> None:
    for name in ("smr_sac", "smr_redq"):
        model = make_model(name, "Hopper-v5")
        assert model.target_entropy == -3.0  # -|A|, not MBPO's -1
        assert model.exploration == "mean"
        assert np.allclose(model.action_noise._sigma, 0.1)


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
