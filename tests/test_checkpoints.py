"""The phase schedule under SB3's own callbacks: checkpoints, callback trees and load() overrides."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback, EveryNTimesteps
from stable_baselines3.common.env_util import make_vec_env

from sb3_speq import SPEQ, StabilizationCallback
from tests.conftest import tiny_kwargs
from tests.test_schedule import Log


def snippet_model(**overrides: object) -> SPEQ:
    """A model with phases every 200 env steps: F = 200, N = 50, 100 random steps."""
    kwargs: dict = {
        "policy_kwargs": {"net_arch": [32, 32]},
        "learning_starts": 100,
        "stabilization_freq": 200,
        "stabilization_steps": 50,
        "seed": 0,
    }
    return SPEQ("MlpPolicy", "Pendulum-v1", **{**kwargs, **overrides})


def counts(model: SPEQ) -> tuple[int, int, int]:
    return model.n_stabilization_phases, model.critic_updates_stabilization, model.n_scheduled_phases


@pytest.mark.parametrize("save_freq", [100, 200, 300])
@pytest.mark.parametrize("listener", ["none", "before", "after"])
def test_a_checkpoint_at_any_step_resumes_to_the_phases_of_the_uninterrupted_run(
    save_freq: int, listener: str, tmp_path: Path
) -> None:
    reference = snippet_model()
    reference.learn(350)
    model = snippet_model()
    checkpoint = CheckpointCallback(save_freq, str(tmp_path / "ckpt"), "speq", save_replay_buffer=True)
    callbacks: list[BaseCallback] = {"none": [checkpoint], "before": [Log(), checkpoint], "after": [checkpoint, Log()]}[
        listener
    ]
    model.learn(250, callback=callbacks)
    at = save_freq if save_freq <= 250 else 200 if save_freq == 300 else save_freq
    if save_freq > 250:  # no checkpoint before 250: take one by hand at 250
        model.save(tmp_path / "ckpt" / "speq_250_steps")
        model.save_replay_buffer(tmp_path / "ckpt" / "speq_replay_buffer_250_steps")
        at = 250
    loaded = SPEQ.load(tmp_path / "ckpt" / f"speq_{at}_steps", env=model.get_env())
    loaded.load_replay_buffer(tmp_path / "ckpt" / f"speq_replay_buffer_{at}_steps")
    loaded.learn(350 - at, reset_num_timesteps=False)
    assert counts(loaded) == counts(reference) == (1, 50, 1)


def test_a_checkpoint_at_a_multiple_of_f_runs_its_owed_phase_after_loading(tmp_path: Path) -> None:
    m = snippet_model()
    m.learn(250, callback=CheckpointCallback(200, str(tmp_path / "ckpt"), "speq", save_replay_buffer=True))
    assert m.n_stabilization_phases == 1
    loaded = SPEQ.load(tmp_path / "ckpt" / "speq_200_steps", env=m.get_env())
    assert loaded.pending_stabilization_phases == 1  # saved before the phase of step 200 ran
    loaded.load_replay_buffer(tmp_path / "ckpt" / "speq_replay_buffer_200_steps")
    loaded.learn(150, reset_num_timesteps=False)
    reference = snippet_model()
    reference.learn(350)
    assert counts(loaded) == counts(reference) == (1, 50, 1)


def critics(model: SPEQ) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.critic.parameters()]


def test_one_schedule_whatever_the_callback_tree() -> None:
    def run(make_callback):  # type: ignore[no-untyped-def]
        log = Log()
        model = snippet_model()
        model.learn(450, callback=make_callback(log))
        return model, log

    reference, _ = run(lambda log: None)
    assert counts(reference) == (2, 100, 2)
    trees = {
        "alone": lambda log: log,
        "list": lambda log: [log],
        "CallbackList": lambda log: CallbackList([log]),  # the snippet: 4 phases before
        "nested lists": lambda log: CallbackList([CallbackList([log]), StabilizationCallback()]),
        "EveryNTimesteps": lambda log: EveryNTimesteps(50, log),
        "EvalCallback": lambda log: EvalCallback(
            gym.make("Pendulum-v1"), callback_on_new_best=log, eval_freq=1000, n_eval_episodes=1, verbose=0
        ),
    }
    for name, make in trees.items():
        model, log = run(make)
        assert counts(model) == counts(reference), name
        assert log.phases == [200, 400], name  # every listener hears about every phase, once
        for a, b in zip(critics(model), critics(reference)):
            assert th.equal(a, b), name


def test_phases_run_by_hand_are_counted_apart_from_the_schedule() -> None:
    model = snippet_model()
    model.learn(150)
    model.stabilize(10)
    model.learn(100, reset_num_timesteps=False)  # the schedule's phase at 200 still runs
    assert (model.n_stabilization_phases, model.n_scheduled_phases, model.critic_updates_stabilization) == (2, 1, 60)


def test_load_overrides_of_f_keep_the_phases_owed_not_the_past_ones(tmp_path: Path) -> None:
    model = snippet_model()
    model.learn(1000)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "rb")
    loaded = SPEQ.load(tmp_path / "model", env=model.get_env(), stabilization_freq=100)
    loaded.load_replay_buffer(tmp_path / "rb")
    assert loaded.pending_stabilization_phases == 0  # not 5 more for the multiples of 100 already passed
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.n_stabilization_phases - model.n_stabilization_phases == 2  # at 1100 and 1200


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"stabilization_freq": -1}, r"stabilization_freq must be an integer >= 0, got -1"),
        ({"stabilization_steps": 1.5}, r"stabilization_steps must be an integer >= 0, got 1.5"),
        ({"stabilization_impl": "bogus"}, r"stabilization_impl must be one of \('fast', 'reference'\), got 'bogus'"),
        ({"tau": 2.0}, r"tau must be a number in \[0, 1\], got 2.0"),
        ({"early_stopping": {"patience": 10, "check_freq": 0}}, r"early_stopping.check_freq must be an integer >= 1, got 0"),
        ({"stabilization_patience": -5}, r"\['stabilization_patience'\] are not SPEQ arguments"),
        ({"stabilization_metric": "bogus"}, r"\['stabilization_metric'\] are not SPEQ arguments"),
    ],
)
def test_load_checks_what_the_constructor_checks(overrides: dict, message: str, tmp_path: Path) -> None:
    snippet_model().save(tmp_path / "model")
    with pytest.raises(ValueError, match=message):
        SPEQ.load(tmp_path / "model", **overrides)
    if not any(
        k.startswith("stabilization_") and k not in ("stabilization_freq", "stabilization_steps", "stabilization_impl")
        for k in overrides
    ):
        with pytest.raises(ValueError, match=message):
            snippet_model(**overrides)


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
    assert log.phases == phases  # the owed phase first, then the new settings' own


def test_a_new_run_after_a_stop_at_a_boundary_runs_the_owed_phase_first(tmp_path: Path) -> None:
    """docs/speq.md, "Checkpoints": a phase owed when a run stopped runs first in the next one, even a new one."""
    model = load(checkpoint_with_a_phase_owed(tmp_path))
    log = Log()
    model.learn(250, callback=log, reset_num_timesteps=True)
    assert log.phases == [0, 100, 200]
    assert model.n_scheduled_phases == 3


def test_a_model_saved_without_its_schedule_owes_nothing(tmp_path: Path) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1")  # the class's F, learning_starts and N
    model.num_timesteps = 20_000
    for name in ("phase_schedule", "_schedule_key", "n_scheduled_phases"):  # this version's and the last one's
        model.__dict__.pop(name, None)
    model.save(tmp_path / "model")
    assert SPEQ.load(tmp_path / "model").pending_stabilization_phases == 0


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


def test_load_with_an_env_checks_the_saved_schedule(tmp_path: Path) -> None:
    SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=3)).save(tmp_path / "f3")
    with pytest.raises(ValueError, match=r"train_freq steps x n_envs \(1 x 4\), got 3"):
        SPEQ.load(tmp_path / "f3", env=make_vec_env("Pendulum-v1", n_envs=4))
