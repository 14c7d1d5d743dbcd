"""Counters and the paper's gradient-step count (Table 1: each network update counts once)."""

from __future__ import annotations

from stable_baselines3.common.logger import configure

from sb3_speq import SPEQ
from tests.conftest import tiny_kwargs


def test_counters_after_learning() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=50))
    model.learn(350)
    assert model.n_stabilization_phases == 3
    assert model.critic_updates_stabilization == 3 * 20
    assert model.critic_updates_online == 350 - 50  # UTD 1 once learning started
    assert model.actor_updates == 350 - 50
    assert model.total_gradient_steps == 2 * (300 + 60) + 300


def test_policy_delay_and_utd_change_the_counts() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, gradient_steps=4, policy_delay=4))
    model.learn(150)
    assert model.critic_updates_online == 4 * 100
    assert model.actor_updates == 100
    assert model.total_gradient_steps == 2 * 400 + 100


def test_ensemble_size_counts_each_critic() -> None:
    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        **tiny_kwargs(policy_kwargs={"net_arch": [16], "n_critics": 5}, n_target_critics=2, stabilization_freq=0),
    )
    model.learn(100)
    assert model.total_gradient_steps == 5 * 50 + 50


def test_counters_are_logged(tmp_path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200, log_interval=1)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "train/total_gradient_steps",
        "speq/total_gradient_steps",
        "speq/n_stabilization_phases",
        "speq/critic_updates_online",
        "speq/critic_updates_stabilization",
        "speq/actor_updates",
        "speq/phase_seconds",
        "speq/phase_critic_loss_start",
        "speq/phase_critic_loss_end",
    ):
        assert key in header
