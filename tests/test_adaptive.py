"""Adaptive stabilization: phases that stop when the held-out validation metric stops improving."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ
from sb3_speq.presets import make_model
from sb3_speq.speq import early_stopping, fast_phase
from sb3_speq.speq.early_stopping import PhaseValidation
from tests.conftest import tiny_kwargs


def adaptive(stopping: dict | None = None, **overrides: object) -> SPEQ:
    """A model with 400 env steps in its buffer whose phases stop early (``stopping``: its early-stopping fields)."""
    settings = {"stabilization_freq": 0, "early_stopping": {"patience": 300, "check_freq": 100, **(stopping or {})}}
    kwargs = tiny_kwargs(**settings, **overrides)
    model = SPEQ("MlpPolicy", "Pendulum-v1", **kwargs)
    model.learn(400)
    return model


def scripted(monkeypatch: pytest.MonkeyPatch, values: list[float]) -> list[int]:
    """The metric returns ``values`` in order, one per check; returns the steps it was checked at."""
    steps: list[int] = []
    sequence: Iterator[float] = iter(values)
    check = PhaseValidation.check

    def metric(self: PhaseValidation) -> float:
        return next(sequence)

    def recording_check(self: PhaseValidation, step: int) -> bool:
        steps.append(step)
        return check(self, step)

    monkeypatch.setattr(PhaseValidation, "metric", metric)
    monkeypatch.setattr(PhaseValidation, "check", recording_check)
    return steps


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_validation_set_is_held_out_of_every_training_batch(impl: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = adaptive({"val_fraction": 0.5}, stabilization_impl=impl)
    drawn: list[np.ndarray] = []
    if impl == "fast":
        original = fast_phase.FastStabilization.sample_indices

        def sample(self, positions=None):  # type: ignore[no-untyped-def]
            rows = original(self, positions)
            drawn.append(rows.numpy() // self.n_envs)
            return rows

        monkeypatch.setattr(fast_phase.FastStabilization, "sample_indices", sample)
    else:
        buffer = model.replay_buffer
        original_get = buffer._get_samples

        def get_samples(batch_inds, env=None):  # type: ignore[no-untyped-def]
            drawn.append(np.asarray(batch_inds))
            return original_get(batch_inds, env)

        monkeypatch.setattr(buffer, "_get_samples", get_samples)
    held_out: list[np.ndarray] = []
    init = PhaseValidation.__post_init__

    def keep(self: PhaseValidation) -> None:
        init(self)
        held_out.append(self.positions)

    monkeypatch.setattr(PhaseValidation, "__post_init__", keep)
    buffer_before = model.replay_buffer.size()
    model.stabilize(200)
    assert len(held_out) == 1 and len(held_out[0]) == 200  # half of the 400 positions (the floor is capped by it)
    trained = np.concatenate(drawn)
    assert len(trained) == 200 * model.batch_size
    assert not np.isin(trained, held_out[0]).any()
    assert model.replay_buffer.size() == buffer_before  # held out of the phase, not removed from the buffer


def test_metric_is_deterministic_between_checks() -> None:
    for metric in ("td", "policy"):
        model = adaptive({"metric": metric, "restore_best": False}, policy_kwargs={"net_arch": [32], "dropout_rate": 0.3})
        model.policy.set_training_mode(True)  # as in a phase: dropout on, yet the metric runs without it
        validation = PhaseValidation(model, model.early_stopping, 10_000)
        first = validation.metric()
        assert validation.metric() == first
        assert model.critic.training  # modes restored
        model.stabilize(10)
        assert validation.metric() != first  # the critics changed, so the metric did


def test_a_plateau_stops_the_phase_at_the_expected_update(monkeypatch: pytest.MonkeyPatch) -> None:
    model = adaptive()
    before = model.critic_updates_stabilization
    # checks at 0, 100, 200, ...: best at 300, no improvement after it, patience 300: stop at 600
    steps = scripted(monkeypatch, [10.0, 9.0, 8.0, 7.0, 7.0, 7.5, 7.0, 6.0, 5.0])
    stats = model.stabilize(2_000)
    assert steps == [0, 100, 200, 300, 400, 500, 600]
    assert stats["updates"] == 600 and stats["stopped_early"] == 1.0
    assert (stats["val_first"], stats["val_best"], stats["val_last"], stats["val_best_step"]) == (10.0, 7.0, 7.0, 300)
    assert model.critic_updates_stabilization == before + 600
    assert model.n_stabilization_phases == 1


def test_min_steps_is_a_warm_up(monkeypatch: pytest.MonkeyPatch) -> None:
    # the metric is lowest before the first update, then rises and falls (as the held-out TD error of
    # a Hopper phase does); the checks of the warm-up (0 and 100) are recorded but cannot be the best
    model = adaptive({"min_steps": 200})
    steps = scripted(monkeypatch, [1.0, 5.0, 4.0, 3.0, 3.0, 3.0, 3.0, 2.0])
    stats = model.stabilize(2_000)
    assert steps == [0, 100, 200, 300, 400, 500, 600]
    assert stats["updates"] == 600 and stats["stopped_early"] == 1.0
    assert (stats["val_first"], stats["val_best"], stats["val_best_step"]) == (1.0, 3.0, 300)
    # without the warm-up the same curve stops at 300 and restores the critics the phase started from
    model = adaptive()
    scripted(monkeypatch, [1.0, 5.0, 4.0, 3.0, 3.0])
    stats = model.stabilize(2_000)
    assert (stats["updates"], stats["val_best_step"]) == (300, 0)


def test_a_phase_that_ends_within_the_warm_up(capsys: pytest.CaptureFixture[str]) -> None:
    model = adaptive({"min_steps": 1_000}, verbose=1)
    stats = model.stabilize(250)  # by hand, shorter than the warm-up: no check counts, nothing restored
    assert stats["updates"] == 250 and stats["stopped_early"] == 0.0
    assert np.isnan(stats["val_best"]) and np.isnan(stats["val_best_step"]) and stats["val_checks"] == 4
    line = capsys.readouterr().out.splitlines()[-1]
    assert "best none after the warm-up" in line and "ran all 250" in line and "restored" not in line


def test_an_improving_phase_runs_to_n(monkeypatch: pytest.MonkeyPatch) -> None:
    model = adaptive({"min_delta": 0.01})
    scripted(monkeypatch, [100.0 * 0.9**k for k in range(30)])
    stats = model.stabilize(1_050)
    assert stats["updates"] == 1_050 and stats["stopped_early"] == 0.0
    assert stats["val_checks"] == 12  # 0, 100, ..., 1000 and the last one at 1050
    assert 0.0 < stats["val_seconds"] < stats["seconds"]


def test_improvement_is_sign_safe(monkeypatch: pytest.MonkeyPatch) -> None:
    # policy losses are negative: -100 -> -99.95 is worse, though below 0.999 * best; -100 -> -101 is better
    model = adaptive({"min_delta": 1e-3, "metric": "policy"})
    scripted(monkeypatch, [-100.0, -99.95, -99.95, -99.95, -99.95])
    assert model.stabilize(2_000)["updates"] == 300
    model2 = adaptive({"min_delta": 1e-3, "metric": "policy"})
    scripted(monkeypatch, [-100.0, -101.0, -102.0, -103.0, -104.0, -105.0])
    assert model2.stabilize(500)["stopped_early"] == 0.0


def test_restoring_the_best_critics_restores_them_exactly(monkeypatch: pytest.MonkeyPatch) -> None:
    model = adaptive()
    snapshots: dict[int, list[th.Tensor]] = {}
    check = PhaseValidation.check

    def recording_check(self: PhaseValidation, step: int) -> bool:
        snapshots[step] = [p.detach().clone() for p in self._params()]
        return check(self, step)

    values = iter([5.0, 4.0, 3.0, 3.5, 3.6, 3.7, 3.8])
    monkeypatch.setattr(PhaseValidation, "metric", lambda self: next(values))
    monkeypatch.setattr(PhaseValidation, "check", recording_check)
    stats = model.stabilize(2_000)
    assert stats["updates"] == 500 and stats["val_best_step"] == 200
    now = [*model.critic.parameters(), *model.critic_target.parameters()]
    assert all(th.equal(a, b) for a, b in zip(snapshots[200], now))
    assert not all(th.equal(a, b) for a, b in zip(snapshots[500], now))


def test_early_stopping_on_the_compiled_path() -> None:
    model = adaptive({"patience": 200}, stabilization_compile=True)
    stats = model.stabilize(3_000)
    assert stats["compiled"] == 1.0
    assert stats["updates"] <= 3_000 and stats["val_checks"] >= 3
    assert np.isfinite(stats["val_best"]) and stats["val_best"] <= stats["val_first"]


def test_settings_survive_save_and_load(tmp_path: Path) -> None:
    model = adaptive({"min_delta": 0.02, "metric": "policy", "restore_best": False})
    model.save(tmp_path / "adaptive")
    loaded = SPEQ.load(tmp_path / "adaptive")
    assert loaded.early_stopping == model.early_stopping
    assert loaded.early_stopping is not None and loaded.early_stopping.metric == "policy"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"patience": 0}, r"early_stopping.patience must be an integer >= 1, got 0"),
        ({"patience": -5}, r"early_stopping.patience must be an integer >= 1, got -5"),
        ({"patience": 10, "check_freq": 0}, r"early_stopping.check_freq must be an integer >= 1, got 0"),
        ({"patience": 10, "min_steps": -1}, r"early_stopping.min_steps must be an integer >= 0, got -1"),
        ({"patience": 10, "min_delta": -0.1}, r"early_stopping.min_delta must be a number >= 0, got -0.1"),
        (
            {"patience": 10, "metric": "bogus"},
            r"early_stopping.metric must be one of \('td', 'policy', 'converged'\), got 'bogus'",
        ),
        ({"patience": 10, "val_fraction": 0.0}, r"early_stopping.val_fraction must be a number in \(0, 0.5\], got 0.0"),
        ({"patience": 10, "val_fraction": 5.0}, r"early_stopping.val_fraction must be a number in \(0, 0.5\], got 5.0"),
        ({"patience": 10, "restore_best": "no"}, r"early_stopping.restore_best must be one of \(True, False\), got 'no'"),
        ({"patience": 10, "restore_best": 1}, r"early_stopping.restore_best must be one of \(True, False\), got 1"),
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


def test_validation_floor_and_cap() -> None:
    assert early_stopping.VALIDATION_MIN == 1_280 and early_stopping.VALIDATION_MAX == 20_000
    model = adaptive()
    validation = PhaseValidation(model, model.early_stopping, 10_000)
    assert len(validation.positions) == 200  # the floor, capped at half of the 400 filled positions


# ------------------------------------------------------------------ early stopping meets odd data


def test_a_buffer_that_cannot_hold_out_a_set_is_refused_at_construction() -> None:
    from stable_baselines3 import HerReplayBuffer

    with pytest.raises(
        ValueError, match=r"early_stopping needs SB3's ReplayBuffer .* got replay_buffer_class=HerReplayBuffer"
    ):
        SPEQ("MlpPolicy", "Pendulum-v1", replay_buffer_class=HerReplayBuffer, **tiny_kwargs(early_stopping={"patience": 10}))


def test_the_held_out_td_error_uses_the_n_step_targets_the_phase_trains_on() -> None:
    model = adaptive(n_steps=3)
    validation = PhaseValidation(model, model.early_stopping, 10_000)
    state = np.random.get_state()
    samples = model.replay_buffer._get_samples(validation.positions)  # type: ignore[union-attr]
    np.random.set_state(state)
    rewards = th.cat([chunk["rewards"] for chunk in validation._data])  # type: ignore[misc]
    discounts = th.cat([chunk["discounts"] for chunk in validation._data])  # type: ignore[misc]
    assert th.equal(rewards, samples.rewards)
    assert th.equal(discounts, samples.discounts * (1 - samples.dones))  # type: ignore[operator]
    one_step = th.as_tensor(model.replay_buffer.rewards[validation.positions, 0]).reshape(-1, 1)  # type: ignore[union-attr]
    assert not th.allclose(rewards, one_step)  # n-step returns, not single rewards
    assert (discounts < 0.98).any()  # gamma^3 where the 3 steps are in one episode, not gamma


def test_a_non_finite_held_out_value_raises_as_a_training_loss_does() -> None:
    from sb3_speq import NonFiniteLossError

    model = adaptive()
    model.replay_buffer.rewards[:] = np.nan  # type: ignore[union-attr]
    with pytest.raises(
        NonFiniteLossError,
        match=r"held-out validation td is nan after 0 updates .* in stabilization phase 1; training stopped",
    ):
        model.stabilize(500)


def test_stopped_early_only_when_updates_were_left(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    model = adaptive(verbose=1)
    scripted(monkeypatch, [3.0, 2.0, 1.0, 1.0])  # the plateau check (300 - 200 >= patience 100) lands on update 300 of 300
    model.early_stopping = early_stopping.EarlyStopping(patience=100, check_freq=100)
    stats = model.stabilize(300)
    assert stats["updates"] == 300 and stats["stopped_early"] == 0.0
    assert "ran all 300" in capsys.readouterr().out


def test_the_floor_and_the_cap_count_transitions() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("Pendulum-v1", n_envs=4, seed=0)
    model = SPEQ(
        "MlpPolicy", env, **tiny_kwargs(learning_starts=10_000, stabilization_freq=0, early_stopping={"patience": 10})
    )
    model.learn(3_000)  # 750 positions of 4 transitions
    validation = PhaseValidation(model, model.early_stopping, 10_000)
    assert len(validation.positions) * 4 == early_stopping.VALIDATION_MIN  # 320 positions, not 1,280 (or half the buffer)


def test_no_training_on_the_slot_sb3_never_samples() -> None:
    model = adaptive(buffer_size=300, optimize_memory_usage=True, replay_buffer_kwargs={"handle_timeout_termination": False})
    buffer = model.replay_buffer
    assert buffer is not None and buffer.full
    validation = PhaseValidation(model, model.early_stopping, 10_000)
    assert buffer.pos not in validation.train_positions and buffer.pos not in validation.positions
    assert len(validation.train_positions) + len(validation.positions) == buffer.buffer_size - 1


def converged(**stopping: object) -> SPEQ:
    return adaptive({"metric": "converged", **stopping})


def test_the_convergence_rule_stops_a_long_phase_on_a_small_buffer_well_before_n() -> None:
    model = converged(tolerance=0.08, patience=300, check_freq=100)
    critics = [p.detach().clone() for p in model.critic.parameters()]
    stats = model.stabilize(20_000)
    assert stats.validation is not None and stats.validation.metric == "converged"
    assert stats.validation.stopped_early and stats.updates < 5_000
    assert stats.updates % 100 == 0 and stats.validation.last < 0.08
    assert not stats.validation.restored  # the critics at the stop are the phase's result
    assert any(not th.equal(a, b) for a, b in zip(critics, model.critic.parameters()))
    assert model.critic_updates_stabilization == stats.updates


def test_the_convergence_rule_never_stops_inside_its_warm_up() -> None:
    # every check is under a tolerance of 1.0: the rule would stop at its first chance
    model = converged(tolerance=1.0, patience=1, check_freq=100, min_steps=1_000)
    stats = model.stabilize(5_000)
    assert stats.updates == 1_000 and stats.validation is not None and stats.validation.stopped_early
    assert stats.validation.checks == 10  # 100, 200, ..., 1,000: none before the warm-up ended stopped it


def test_the_convergence_rule_runs_all_n_when_the_critics_keep_moving() -> None:
    model = converged(tolerance=1e-9, patience=100, check_freq=100)
    stats = model.stabilize(600)
    assert stats.updates == 600 and stats.validation is not None and not stats.validation.stopped_early


def test_the_tolerance_is_checked() -> None:
    with pytest.raises(ValueError, match=r"early_stopping.tolerance must be a number > 0, got 0"):
        early_stopping.EarlyStopping(patience=10, metric="converged", tolerance=0)


def test_the_lag_is_checked() -> None:
    with pytest.raises(
        ValueError, match=r"early_stopping.lag must be a multiple of early_stopping.check_freq \(100\), got 150"
    ):
        early_stopping.EarlyStopping(patience=10, metric="converged", check_freq=100, lag=150)
    with pytest.raises(ValueError, match=r"early_stopping.lag must be an integer >= 1, got 0"):
        early_stopping.EarlyStopping(patience=10, metric="converged", lag=0)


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
    assert stats.validation is not None and stats.validation.checks == 0
    line = stats.describe(1, model.num_timesteps, 300)
    assert "none measured: no check had the lag's updates behind it" in line and "warm-up" not in line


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
    check = early_stopping.ConvergenceCheck(model, settings, 1_000)

    def probe_values() -> th.Tensor:
        model.critic.set_training_mode(False)
        with th.no_grad():
            return th.stack(model.critic(check._obs, check._actions)).mean(dim=0)

    values = []
    for step in (0, 100, 200, 300):
        values.append(probe_values())
        check.check(step)
        with th.no_grad():  # move the critics as a phase would
            for param in model.critic.parameters():
                param.add_(0.01 * th.randn_like(param))
    # no change before there are 200 updates behind, then each against the values two checks back
    assert [step for step, _ in check.curve] == [200, 300]
    for (_, change), now, earlier in zip(check.curve, values[2:], values[:2]):
        expected = float((now - earlier).abs().mean() / now.abs().mean())
        assert change == pytest.approx(expected, rel=1e-5)


def test_a_lag_delays_the_first_stop_to_the_first_lagged_change() -> None:
    # every change is under a tolerance of 1.0: without a lag the rule stops at its first check (100)
    model = converged(tolerance=1.0, patience=1, check_freq=100, lag=500)
    stats = model.stabilize(5_000)
    assert stats.updates == 500 and stats.validation is not None and stats.validation.stopped_early
    assert stats.validation.checks == 1


def test_early_stopping_names_a_field_that_is_not_a_string() -> None:
    with pytest.raises(ValueError, match=r"unknown field\(s\) \[1, 'typo'\]"):
        early_stopping.EarlyStopping.parse({1: 2, "typo": 3, "patience": 3})
