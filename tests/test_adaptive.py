"""Adaptive stabilization: phases that stop once the critics' values on a probe batch have converged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ, NonFiniteLossError
from sb3_speq.common import early_stopping
from sb3_speq.common.early_stopping import EarlyStopping
from sb3_speq.presets import make_model
from tests.conftest import tiny_kwargs


def converged(verbose: int = 0, **stopping: object) -> SPEQ:
    """A model with 400 env steps in its buffer whose phases stop on the convergence rule (``stopping``: its fields)."""
    settings = {"stabilization_freq": 0, "early_stopping": {"patience": 300, "check_freq": 100, **stopping}}
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(**settings), verbose=verbose)
    model.learn(400)
    return model


def test_early_stopping_on_the_compiled_path() -> None:
    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        **tiny_kwargs(stabilization_freq=0, stabilization_compile=True, early_stopping={"patience": 200, "check_freq": 100}),
    )
    model.learn(400)
    stats = model.stabilize(3_000)
    assert stats["compiled"] == 1.0
    assert stats["updates"] <= 3_000 and stats["val_checks"] >= 3
    assert np.isfinite(stats["val_best"]) and stats["val_best"] <= stats["val_first"]


def test_settings_survive_save_and_load(tmp_path: Path) -> None:
    model = converged(tolerance=0.03, lag=200)
    model.save(tmp_path / "adaptive")
    loaded = SPEQ.load(tmp_path / "adaptive")
    assert (
        loaded.early_stopping == model.early_stopping == EarlyStopping(patience=300, check_freq=100, tolerance=0.03, lag=200)
    )


def test_a_model_saved_with_the_retired_held_out_rule_says_how_to_load_it(tmp_path: Path) -> None:
    model = converged()
    assert model.early_stopping is not None
    # what a model saved with the held-out rule pickled: its fields beside the ones left
    for key, value in {"metric": "td", "min_delta": 0.0, "val_fraction": 0.05, "restore_best": True}.items():
        object.__setattr__(model.early_stopping, key, value)
    model.save(tmp_path / "held_out")
    with pytest.raises(ValueError, match=r"saved with metric='td', the held-out rule, which is retired.*custom_objects="):
        SPEQ.load(tmp_path / "held_out")
    fixed = SPEQ.load(tmp_path / "held_out", custom_objects={"early_stopping": None})
    assert fixed.early_stopping is None and fixed.num_timesteps == 400
    rule = SPEQ.load(tmp_path / "held_out", custom_objects={"early_stopping": EarlyStopping(patience=50)})
    assert rule.early_stopping == EarlyStopping(patience=50)
    # a model saved with the convergence rule before the retirement pickled metric="converged": it loads as it was
    object.__setattr__(model.early_stopping, "metric", "converged")
    model.save(tmp_path / "converged")
    assert SPEQ.load(tmp_path / "converged").early_stopping == EarlyStopping(patience=300, check_freq=100)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"patience": 0}, r"early_stopping.patience must be an integer >= 1, got 0"),
        ({"patience": -5}, r"early_stopping.patience must be an integer >= 1, got -5"),
        ({"patience": 10, "check_freq": 0}, r"early_stopping.check_freq must be an integer >= 1, got 0"),
        ({"patience": 10, "min_steps": -1}, r"early_stopping.min_steps must be an integer >= 0, got -1"),
        ({"patience": 10, "tolerance": 0}, r"early_stopping.tolerance must be a number > 0, got 0"),
        ({"patience": 10, "metric": "td"}, r"\['metric'\] belong to the held-out rule, which is retired"),
        ({"patience": 10, "min_delta": 0.1, "val_fraction": 0.1}, r"\['min_delta', 'val_fraction'\] belong to the held-out"),
        ({"check_freq": 10}, r"early_stopping needs a patience"),
        ({"patience": 10, "warmup": 5}, r"early_stopping: unknown field\(s\) \['warmup'\]"),
    ],
)
def test_bad_settings(overrides: dict, message: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=message):
        SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(early_stopping=overrides))
    # the same checks, with the same errors, for what load() overrides (RL Zoo's -i with -params)
    SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs()).save(tmp_path / "model")
    with pytest.raises(ValueError, match=message):
        SPEQ.load(tmp_path / "model", early_stopping=overrides)


def test_a_buffer_the_probe_batch_cannot_be_read_from_is_refused_at_construction() -> None:
    from stable_baselines3 import HerReplayBuffer

    with pytest.raises(
        ValueError, match=r"early_stopping needs SB3's ReplayBuffer .* got replay_buffer_class=HerReplayBuffer"
    ):
        SPEQ("MlpPolicy", "Pendulum-v1", replay_buffer_class=HerReplayBuffer, **tiny_kwargs(early_stopping={"patience": 10}))


def test_a_non_finite_change_raises_as_a_training_loss_does() -> None:
    model = converged()
    model.replay_buffer.observations[:] = np.nan  # type: ignore[union-attr]
    with pytest.raises(NonFiniteLossError, match=r"stabilization phase 1; training stopped"):
        model.stabilize(500)


def test_stopped_early_only_when_updates_were_left(capsys: pytest.CaptureFixture[str]) -> None:
    # every change is under a tolerance of 1.0 from update 0; a patience of 300 is reached on update 300 of 300
    model = converged(tolerance=1.0, patience=300, verbose=1)
    stats = model.stabilize(300)
    assert stats["updates"] == 300 and stats["stopped_early"] == 0.0
    assert "ran all 300" in capsys.readouterr().out
    assert model.stabilize(400)["updates"] == 300  # with updates left, the same rule stops there


def test_the_convergence_rule_stops_a_long_phase_on_a_small_buffer_well_before_n() -> None:
    model = converged(tolerance=0.08, patience=300, check_freq=100)
    critics = [p.detach().clone() for p in model.critic.parameters()]
    stats = model.stabilize(20_000)
    assert stats.convergence is not None and stats.convergence.stopped_early and stats.updates < 5_000
    assert stats.updates % 100 == 0 and stats.convergence.last < 0.08
    assert any(not th.equal(a, b) for a, b in zip(critics, model.critic.parameters()))
    assert model.critic_updates_stabilization == stats.updates


def test_the_convergence_rule_never_stops_inside_its_warm_up() -> None:
    # every check is under a tolerance of 1.0: the rule would stop at its first chance
    model = converged(tolerance=1.0, patience=1, check_freq=100, min_steps=1_000)
    stats = model.stabilize(5_000)
    assert stats.updates == 1_000 and stats.convergence is not None and stats.convergence.stopped_early
    assert stats.convergence.checks == 10  # 100, 200, ..., 1,000: none before the warm-up ended stopped it


def test_the_convergence_rule_runs_all_n_when_the_critics_keep_moving() -> None:
    model = converged(tolerance=1e-9, patience=100, check_freq=100)
    stats = model.stabilize(600)
    assert stats.updates == 600 and stats.convergence is not None and not stats.convergence.stopped_early


def test_the_tolerance_is_checked() -> None:
    with pytest.raises(ValueError, match=r"early_stopping.tolerance must be a number > 0, got 0"):
        early_stopping.EarlyStopping(patience=10, tolerance=0)


def test_the_lag_is_checked() -> None:
    with pytest.raises(
        ValueError, match=r"early_stopping.lag must be a multiple of early_stopping.check_freq \(100\), got 150"
    ):
        early_stopping.EarlyStopping(patience=10, check_freq=100, lag=150)
    with pytest.raises(ValueError, match=r"early_stopping.lag must be an integer >= 1, got 0"):
        early_stopping.EarlyStopping(patience=10, lag=0)


def test_a_check_freq_override_keeps_the_presets_lag_in_updates() -> None:
    """``speq_converged``'s lag is 10,000 updates whatever the check interval; a lag the user sets is theirs."""
    for check_freq, lag in ((7, 10_003), (500, 10_000), (1_000, 10_000), (3_000, 9_000)):
        model = make_model("speq_converged", "Pendulum-v1", early_stopping={"check_freq": check_freq})
        assert isinstance(model, SPEQ) and model.early_stopping is not None
        assert (model.early_stopping.check_freq, model.early_stopping.lag) == (check_freq, lag)
    with pytest.raises(ValueError, match=r"lag must be a multiple of early_stopping.check_freq \(7\), got 10$"):
        make_model("speq_converged", "Pendulum-v1", early_stopping={"check_freq": 7, "lag": 10})


def test_a_lag_that_cannot_fit_in_n_is_refused() -> None:
    with pytest.raises(ValueError, match=r"early_stopping.lag \(10000\) must be below stabilization_steps \(5000\)"):
        make_model("speq_converged", "Pendulum-v1", stabilization_steps=5_000)
    # a phase run by hand with fewer updates than the lag says that it measured no change, not "after the warm-up"
    model = converged(tolerance=0.01, patience=100, check_freq=100, lag=500)
    stats = model.stabilize(300)
    assert stats.convergence is not None and stats.convergence.checks == 0
    line = stats.describe(1, model.num_timesteps, 300)
    assert "smallest none measured" in line and "warm-up" not in line


@pytest.mark.parametrize("updates", ["critic_actor", "actor"])
def test_the_stop_rule_needs_a_frozen_policy(updates: str) -> None:
    with pytest.raises(
        ValueError, match=rf"early_stopping needs stabilization_updates='critic'.*got stabilization_updates='{updates}'"
    ):
        make_model("speq_converged", "Pendulum-v1", stabilization_updates=updates)


def test_the_lagged_change_is_against_the_values_lag_updates_earlier() -> None:
    model = converged(tolerance=0.01, patience=100, check_freq=100, lag=200)
    settings = model.early_stopping
    assert settings is not None and settings.lag == 200
    buffer = model.replay_buffer
    assert buffer is not None
    check = early_stopping.ConvergenceCheck(model.critic, buffer, None, settings, 1_000)  # takes step 0's values

    def probe_values() -> th.Tensor:
        model.critic.set_training_mode(False)
        with th.no_grad():
            return th.stack(model.critic(check._obs, check._actions)).mean(dim=0)

    values = [probe_values()]
    for step in (100, 200, 300):
        with th.no_grad():  # move the critics as a phase would
            for param in model.critic.parameters():
                param.add_(0.01 * th.randn_like(param))
        values.append(probe_values())
        check.check(step)
    # no change before there are 200 updates behind, then each against the values two checks back
    assert [step for step, _ in check.curve] == [200, 300]
    for (_, change), now, earlier in zip(check.curve, values[2:], values[:2]):
        expected = float((now - earlier).abs().mean() / now.abs().mean())
        assert change == pytest.approx(expected, rel=1e-5)


def test_a_lag_delays_the_first_stop_to_the_first_lagged_change() -> None:
    # every change is under a tolerance of 1.0: without a lag the rule stops at its first check (100)
    model = converged(tolerance=1.0, patience=1, check_freq=100, lag=500)
    stats = model.stabilize(5_000)
    assert stats.updates == 500 and stats.convergence is not None and stats.convergence.stopped_early
    assert stats.convergence.checks == 1


def test_early_stopping_names_a_field_that_is_not_a_string() -> None:
    with pytest.raises(ValueError, match=r"unknown field\(s\) \[1, 'typo'\]"):
        early_stopping.EarlyStopping.parse({1: 2, "typo": 3, "patience": 3})
