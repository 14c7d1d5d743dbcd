"""SPEQ's phases on sb3-contrib's CrossQ: the critic loss is CrossQ's own, the phases and counters are SPEQ's."""

from __future__ import annotations

import copy
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from sb3_contrib import CrossQ
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from sb3_speq.crossq import SPEQCrossQ, crossq_critic_loss
from sb3_speq.presets import dry_count, make_model, model_gradient_count

SMALL = {"policy_kwargs": {"net_arch": {"pi": [32, 32], "qf": [64, 64]}}, "learning_starts": 200, "seed": 0}


def test_the_critic_loss_is_crossq_train_s_critic_step() -> None:
    """One critic step of ``CrossQ.train()`` and one with this package's loss: the same loss, the same parameters."""
    model = CrossQ("MlpPolicy", "Pendulum-v1", policy_delay=1_000, **SMALL)  # no actor update in the step
    model.learn(300)
    ours = copy.deepcopy(model)
    model.set_logger(configure(None, []))
    state = (np.random.get_state(), th.get_rng_state())
    model.train(gradient_steps=1, batch_size=64)
    np.random.set_state(state[0])
    th.set_rng_state(state[1])
    assert ours.replay_buffer is not None
    ours.policy.set_training_mode(True)
    batch = ours.replay_buffer.sample(64)
    loss = crossq_critic_loss(ours.policy, batch, ours.gamma, th.exp(ours.log_ent_coef.detach()))
    ours.critic.optimizer.zero_grad()
    loss.backward()
    ours.critic.optimizer.step()
    assert loss.item() == model.logger.name_to_value["train/critic_loss"]
    for (name, mine), theirs in zip(ours.critic.state_dict().items(), model.critic.state_dict().values()):
        assert th.equal(mine, theirs), name  # weights, and the BatchRenorm statistics the joint pass updated


def test_phases_run_on_crossq_s_critics_and_are_counted() -> None:
    model = SPEQCrossQ("MlpPolicy", "Pendulum-v1", stabilization_freq=200, stabilization_steps=30, **SMALL)
    actor = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(400)  # phases at 200 and 400
    assert (model.n_stabilization_phases, model.critic_updates_stabilization) == (2, 60)
    assert model.critic_updates_online == 200 and model.actor_updates == 200 // 3
    assert model_gradient_count(model).total == model.total_gradient_steps == 2 * 260 + 66
    counted = dry_count("speq_crossq", 400, 200, stabilization_freq=200, stabilization_steps=30)
    assert counted.total == model.total_gradient_steps
    stats = model.stabilize(20)  # by hand: the actor stays as it is, the critics move
    frozen = [p.detach().clone() for p in model.actor.parameters()]
    model.stabilize(20)
    assert all(th.equal(a, b) for a, b in zip(frozen, model.actor.parameters()))
    assert not all(th.equal(a, b) for a, b in zip(actor, model.actor.parameters()))  # online updates moved it
    assert stats.updates == 20 and not model.policy.training


def test_save_load_keeps_the_schedule_and_the_counters(tmp_path: Path) -> None:
    model = SPEQCrossQ("MlpPolicy", "Pendulum-v1", stabilization_freq=200, stabilization_steps=10, **SMALL)
    model.learn(300)
    model.save(tmp_path / "model")
    loaded = SPEQCrossQ.load(tmp_path / "model", env=gym.make("Pendulum-v1"))
    assert (loaded.n_stabilization_phases, loaded.critic_updates_online) == (1, 100)
    assert loaded.n_scheduled_phases == model.n_scheduled_phases == 1
    loaded.learn(100, reset_num_timesteps=False)  # the phase at 400 runs, once
    assert loaded.n_stabilization_phases == 2 and loaded.num_timesteps == 400


@pytest.mark.parametrize(("name", "value"), [("stabilization_freq", -1), ("stabilization_steps", 1.5)])
def test_bad_settings_are_refused_by_name(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"{name} must be an integer >= 0, got {value}"):
        SPEQCrossQ("MlpPolicy", "Pendulum-v1", **{name: value})
    model = SPEQCrossQ("MlpPolicy", "Pendulum-v1", **SMALL)
    setattr(model, name, value)
    with pytest.raises(ValueError, match=rf"{name} must be an integer >= 0"):
        model.learn(10)


def test_speq_crossq_learns_pendulum() -> None:
    th.set_num_threads(1)
    model = make_model(
        "speq_crossq",
        "Pendulum-v1",
        learning_starts=500,
        stabilization_freq=1_000,
        stabilization_steps=500,
        policy_kwargs={"net_arch": {"pi": [64, 64], "qf": [64, 64]}},
        seed=0,
    )
    model.learn(3_000)
    assert isinstance(model, SPEQCrossQ) and model.n_stabilization_phases == 3
    mean, _ = evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=10)
    assert mean > -400  # a random policy scores about -1,200
