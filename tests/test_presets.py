"""The paper's systems as presets, and their gradient-step counts against Table 1 and real runs."""

from __future__ import annotations

import pytest

from sb3_speq.presets import PRESETS, dry_count, make_model, model_gradient_count


@pytest.mark.parametrize(("preset", "millions"), [("sac", 0.9), ("droq", 12.3), ("speq", 5.4)])
def test_dry_count_reproduces_table_1(preset: str, millions: float) -> None:
    assert dry_count(preset, 300_000).total == pytest.approx(millions * 1e6)


def test_redq_count_with_the_reference_ensemble_of_10() -> None:
    # The paper's 120M corresponds to 20 critics; RedQ's reference code (and this preset) uses 10.
    assert dry_count("redq", 300_000).total == 10 * 20 * 300_000 + 300_000


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_each_preset_runs_and_counts_what_it_did(preset: str) -> None:
    # scale 0.02: 100 random steps and F = 200; N shrunk further to keep the test short
    extra = {"stabilization_steps": 10} if PRESETS[preset].algo == "speq" else {}
    model = make_model(preset, "Pendulum-v1", scale=0.02, seed=0, batch_size=16, policy_kwargs={"net_arch": [16]}, **extra)
    model.learn(250)
    expected = dry_count(preset, 250, learning_starts=model.learning_starts, scale=0.02, **extra)
    assert model_gradient_count(model) == expected
    assert expected.total > 0


def test_unknown_preset() -> None:
    with pytest.raises(ValueError, match=r"preset must be one of .* got 'dqn'"):
        make_model("dqn", "Pendulum-v1")
