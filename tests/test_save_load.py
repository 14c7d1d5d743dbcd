"""save/load keeps the dropout critics, counters and schedule; resumed training equals one run."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ
from tests.conftest import tiny_kwargs
from tests.test_schedule import phase_timesteps


def test_round_trip_keeps_critics_counters_and_settings(tmp_path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(policy_kwargs={"net_arch": [32], "dropout_rate": 0.2}))
    model.learn(250)
    model.save(tmp_path / "speq")
    loaded = SPEQ.load(tmp_path / "speq", env=model.get_env())
    for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values()):
        assert th.equal(a, b)
    for name in (
        "n_stabilization_phases",
        "critic_updates_online",
        "critic_updates_stabilization",
        "actor_updates",
        "stabilization_freq",
        "stabilization_steps",
        "total_gradient_steps",
    ):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded.critic.dropout_rate == 0.2
    assert loaded.critic_target.training  # dropout still on in the target after loading
    obs = np.zeros((3, 3), dtype=np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_resumed_training_runs_phases_at_the_same_timesteps(tmp_path) -> None:
    reference = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=70))
    expected = phase_timesteps(reference, 400)

    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=70))
    first = phase_timesteps(model, 230)
    model.save(tmp_path / "speq")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = SPEQ.load(tmp_path / "speq", env=model.get_env())
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()  # type: ignore[union-attr]
    second = phase_timesteps(loaded, 170, reset_num_timesteps=False)

    assert first + second == expected == [70, 140, 210, 280, 350]
    assert loaded.num_timesteps == 400
    assert loaded.n_stabilization_phases == reference.n_stabilization_phases == 5
    assert loaded.total_gradient_steps == reference.total_gradient_steps


def test_resume_after_a_boundary_at_the_end_of_the_first_run(tmp_path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    assert phase_timesteps(model, 200) == [100, 200]
    model.save(tmp_path / "speq")
    loaded = SPEQ.load(tmp_path / "speq", env=model.get_env())
    loaded.replay_buffer = model.replay_buffer
    # the phase at 200 already ran: the next one is at 300, not again at 200
    assert phase_timesteps(loaded, 150, reset_num_timesteps=False) == [300]


def test_checkpoint_saved_mid_training_loads_and_training_goes_on(tmp_path) -> None:
    """A save() from a callback in the middle of learn() loads, and training goes on."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    checkpoint = CheckpointCallback(save_freq=120, save_path=str(tmp_path), name_prefix="speq")
    model.learn(260, callback=checkpoint)
    saved = tmp_path / "speq_240_steps.zip"
    assert saved.exists()
    loaded = SPEQ.load(saved, env=model.get_env())
    assert loaded.num_timesteps == 240
    before = [p.detach().clone() for p in loaded.critic.parameters()]
    updates = loaded.critic_updates_online
    loaded.learn(60, reset_num_timesteps=False)
    assert all(not th.equal(a, b) for a, b in zip(before, loaded.critic.parameters()))
    assert loaded.critic_updates_online == updates + 60
    # the model that saved mid-run went on training to the end
    assert model.num_timesteps == 260 and model.critic_updates_online == 260 - 50


#: a tiny model whose schedule runs within a few hundred steps
TINY = {"learning_starts": 50, "stabilization_freq": 100, "stabilization_steps": 10, "policy_kwargs": {"net_arch": [8]}}


class MySPEQ(SPEQ):
    """The ordinary way to add one argument to a subclass."""

    def __init__(self, *args: Any, my_flag: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.my_flag = my_flag


def test_a_subclass_with_kwargs_loads_with_overrides(tmp_path: Path) -> None:
    MySPEQ("MlpPolicy", "Pendulum-v1", my_flag=True, **TINY).save(tmp_path / "model")
    model = MySPEQ.load(tmp_path / "model", verbose=0, stabilization_freq=200)
    assert model.verbose == 0 and model.stabilization_freq == 200 and model.my_flag is True
    assert SPEQ.load(tmp_path / "model", verbose=0).verbose == 0
    # still refused: a name that no __init__ of the class takes
    with pytest.raises(ValueError, match=r"\['no_such_argument'\] are not MySPEQ arguments"):
        MySPEQ.load(tmp_path / "model", no_such_argument=1)
    with pytest.raises(ValueError, match=r"stabilization_freq must be"):
        MySPEQ.load(tmp_path / "model", stabilization_freq=-5)


def test_a_model_saved_before_the_phase_machinery_moved_loads() -> None:
    # saved by the tree of 327c5ce, which kept the schedule and the stop rule in sb3_speq.speq; the model
    # pickled their classes by those paths (Pendulum-v1, net_arch [16], F = 200, N = 20, 300 env steps)
    from sb3_speq.common.early_stopping import EarlyStopping
    from sb3_speq.common.schedule import PhaseSchedule

    path = Path(__file__).parent / "data" / "speq_saved_before_common.zip"
    with zipfile.ZipFile(path) as archive:
        saved = archive.read("data").decode()
    assert "sb3_speq.speq.schedule.PhaseSchedule" in saved and "sb3_speq.speq.early_stopping.EarlyStopping" in saved
    model = SPEQ.load(path, env=gym.make("Pendulum-v1"))
    assert model.phase_schedule == PhaseSchedule(freq=200, learning_starts=100, n_updates=20, ran=1)
    assert model.early_stopping == EarlyStopping(patience=200)
    model.learn(200, reset_num_timesteps=False)  # and trains on: the phase at 400
    assert model.num_timesteps == 500 and model.n_stabilization_phases == 2
