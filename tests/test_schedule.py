"""When phases run: every F env steps, n_envs-aware, never before learning_starts."""

from __future__ import annotations

import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_speq import SPEQ, StabilizationCallback
from tests.conftest import tiny_kwargs


def phase_timesteps(model: SPEQ, total: int, **learn_kwargs: object) -> list[int]:
    seen: list[int] = []
    original = model.stabilize

    def spy(n_updates: int, progress_bar: bool = False) -> dict[str, float]:
        seen.append(model.num_timesteps)
        return original(n_updates, progress_bar=progress_bar)

    model.stabilize = spy  # type: ignore[method-assign]
    model.learn(total, **learn_kwargs)  # type: ignore[arg-type]
    del model.stabilize
    return seen


def test_one_env_phase_every_f_steps() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=0))
    assert phase_timesteps(model, 500) == [100, 200, 300, 400, 500]
    assert model.n_stabilization_phases == 5


def test_three_envs_phase_when_num_timesteps_crosses_a_multiple_of_f() -> None:
    env = make_vec_env("Pendulum-v1", n_envs=3, seed=0)
    model = SPEQ("MlpPolicy", env, **tiny_kwargs(learning_starts=0, stabilization_freq=10))
    # num_timesteps runs 3, 6, 9, 12, ...: the first value past each multiple of 10
    assert phase_timesteps(model, 60) == [12, 21, 30, 42, 51, 60]


def test_no_phase_before_learning_starts() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=250))
    assert phase_timesteps(model, 500) == [300, 400, 500]


def test_phase_at_learning_starts_when_it_is_a_multiple_of_f() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=200))
    assert phase_timesteps(model, 300) == [200, 300]


def test_phase_runs_after_the_transition_is_stored_and_before_the_online_update() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=0))
    sizes, online = [], []
    original = model.stabilize

    def spy(n_updates: int, progress_bar: bool = False) -> dict[str, float]:
        sizes.append(model.replay_buffer.size())  # type: ignore[union-attr]
        online.append(model.critic_updates_online)
        return original(n_updates, progress_bar=progress_bar)

    model.stabilize = spy  # type: ignore[method-assign]
    model.learn(100)
    # the buffer holds transitions 1..100; online updates ran after steps 1..99 only
    assert sizes == [100]
    assert online == [99]


@pytest.mark.parametrize("overrides", [{"stabilization_freq": 0}, {"stabilization_steps": 0}])
def test_zero_disables_phases(overrides: dict) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(**overrides))
    assert phase_timesteps(model, 300) == []
    assert model.critic_updates_stabilization == 0


def test_user_callbacks_still_run() -> None:
    calls = []

    def callback(locals_: dict, globals_: dict) -> bool:
        calls.append(1)
        return True

    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    model.learn(120, callback=callback)
    assert len(calls) == 120
    assert model.n_stabilization_phases == 1


@pytest.mark.parametrize(
    ("attribute", "value", "message"),
    [
        ("stabilization_freq", 50, r"stabilization_freq must be >= train_freq steps x n_envs \(100 x 1\), got 50"),
        ("stabilization_freq", -1, r"stabilization_freq must be an integer >= 0, got -1"),
        ("stabilization_steps", 1.5, r"stabilization_steps must be an integer >= 0, got 1.5"),
        ("learning_starts", -5, r"learning_starts must be an integer >= 0, got -5"),
        ("early_stopping", {"patience": 0}, r"early_stopping.patience must be an integer >= 1, got 0"),
        ("stabilization_impl", "quick", r"stabilization_impl must be one of \('fast', 'reference'\), got 'quick'"),
    ],
)
def test_learn_checks_the_settings_it_rereads_before_any_step(attribute: str, value: object, message: str) -> None:
    """A setting changed as an attribute takes effect at the next learn(), so learn() checks it as the constructor does."""
    model = SPEQ("MlpPolicy", "Pendulum-v1", train_freq=100, learning_starts=10, policy_kwargs={"net_arch": [8]}, seed=0)
    setattr(model, attribute, value)
    with pytest.raises(ValueError, match=message):
        model.learn(200)
    assert model.num_timesteps == 0


class Log(StabilizationCallback):
    def __init__(self) -> None:
        super().__init__()
        self.phases: list[int] = []

    def on_phase_end(self, stats: object) -> None:
        self.phases.append(self.model.num_timesteps)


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
    assert log.phases == [100, 200, 300]


def test_every_multiple_of_f_crossed_runs_a_phase() -> None:
    # F = 5 with 5 envs, set under the model after its construction: each step crosses one multiple of F
    # (a smaller F, which a step would cross several times, is refused by learn() as by the constructor)
    model = SPEQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=5), **tiny_kwargs(stabilization_freq=100))
    model.stabilization_freq, model.stabilization_steps = 5, 1
    model.learn(100)
    assert model.num_timesteps == 100
    assert model.n_stabilization_phases == len([k for k in range(1, 21) if 5 * k >= model.learning_starts])
