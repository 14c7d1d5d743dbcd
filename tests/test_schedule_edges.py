"""Edges of the schedule and of a phase's figures that a user reaches: load overrides, episodes, listeners, short runs."""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_speq import SPEQ, StabilizationCallback
from tests.conftest import tiny_kwargs


class Log(StabilizationCallback):
    def __init__(self) -> None:
        super().__init__()
        self.timesteps: list[int] = []

    def on_phase_end(self, stats: object) -> None:
        self.timesteps.append(self.model.num_timesteps)


def checkpoint_with_a_phase_owed(tmp_path: Path) -> Path:
    """F = 100, learning_starts = 100, saved by SB3's CheckpointCallback at 200, before the phase of 200 ran."""
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=100, stabilization_freq=100))
    model.learn(200, callback=CheckpointCallback(200, str(tmp_path), "ckpt", save_replay_buffer=True))
    return tmp_path


def load(folder: Path, **overrides: object) -> SPEQ:
    model = SPEQ.load(folder / "ckpt_200_steps", env=gym.make("Pendulum-v1"), **overrides)
    model.load_replay_buffer(folder / "ckpt_replay_buffer_200_steps")
    return model


@pytest.mark.parametrize(
    ("override", "phases"),
    [
        ({}, [200, 300]),
        ({"stabilization_freq": 150}, [200, 300]),
        ({"stabilization_freq": 300}, [200, 300]),
        ({"stabilization_freq": 1000}, [200]),
        ({"learning_starts": 300}, [200, 300]),
    ],
)
def test_a_load_override_keeps_the_phase_owed(tmp_path: Path, override: dict, phases: list[int]) -> None:
    model = load(checkpoint_with_a_phase_owed(tmp_path), **override)
    assert model.pending_stabilization_phases == 1
    log = Log()
    model.learn(100, callback=log, reset_num_timesteps=False)
    assert log.timesteps == phases  # the owed phase first, then the new settings' own


def test_a_new_run_after_a_stop_at_a_boundary_runs_the_owed_phase_first(tmp_path: Path) -> None:
    """docs/speq.md, "Checkpoints": a phase owed when a run stopped runs first in the next one, even a new one."""
    model = load(checkpoint_with_a_phase_owed(tmp_path))
    log = Log()
    model.learn(250, callback=log, reset_num_timesteps=True)
    assert log.timesteps == [0, 100, 200]
    assert model.n_scheduled_phases == 3


def test_phases_are_refused_with_episode_train_freq() -> None:
    kwargs = tiny_kwargs(learning_starts=0, stabilization_freq=100, train_freq=(1, "episode"))
    with pytest.raises(ValueError, match=r"train_freq must count steps when phases run \(stabilization_freq=100\)"):
        SPEQ("MlpPolicy", "Pendulum-v1", **kwargs)
    # without phases an episode train_freq is SAC's and stays allowed
    SPEQ("MlpPolicy", "Pendulum-v1", **{**kwargs, "stabilization_freq": 0}).learn(250)


def test_one_listener_passed_twice_hears_each_phase_once() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=0))
    log = Log()
    model.learn(300, callback=[log, log])
    assert log.timesteps == [100, 200, 300]


def test_a_model_saved_without_its_schedule_owes_nothing(tmp_path: Path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1")  # the class's F, learning_starts and N
    model.num_timesteps = 20_000
    for name in ("phase_schedule", "_schedule_key", "n_scheduled_phases"):  # this version's and the last one's
        model.__dict__.pop(name, None)
    model.save(tmp_path / "model")
    assert SPEQ.load(tmp_path / "model").pending_stabilization_phases == 0


def test_the_verbose_line_says_why_there_is_no_q_bias_and_shows_two_loss_windows(capsys: pytest.CaptureFixture[str]) -> None:
    # Pendulum's episodes are cut at 200 steps, shorter than the 299-step truncation margin of the Q-bias
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=0, stabilization_freq=0), verbose=1)
    model.learn(300)
    capsys.readouterr()
    model.stabilize(300)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "nan" not in line and "Q-bias n/a" in line
    match = re.search(r"critic loss (\S+) -> (\S+),", line)
    assert match is not None and match.group(1) != match.group(2)  # the first and the last 150 updates
