"""The paper's systems as presets, and their gradient-step counts against Table 1 and real runs."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_speq import SPEQ
from sb3_speq.common.early_stopping import EarlyStopping
from sb3_speq.presets import PRESETS, Preset, dry_count, make_model, model_gradient_count


@pytest.mark.parametrize(("preset", "millions"), [("sac", 0.9), ("droq", 12.3), ("speq", 5.4)])
def test_dry_count_reproduces_table_1(preset: str, millions: float) -> None:
    assert dry_count(preset, 300_000).total == pytest.approx(millions * 1e6)


def test_redq_count_with_the_reference_ensemble_of_10() -> None:
    # The paper's 120M corresponds to 20 critics; RedQ's reference code (and this preset) uses 10.
    assert dry_count("redq", 300_000).total == 10 * 20 * 300_000 + 300_000


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_each_preset_runs_and_counts_what_it_did(preset: str) -> None:
    # scale 0.02: 100 random steps and F = 200; N shrunk further to keep the test short (above a stop rule's lag,
    # 10,000 x 0.02 = 200 updates, which a shorter phase could never reach)
    lag = (PRESETS[preset].early_stopping or {}).get("lag")
    extra = {"stabilization_steps": 10 if lag is None else 300} if PRESETS[preset].algo == "speq" else {}
    model = make_model(preset, "Pendulum-v1", scale=0.02, seed=0, batch_size=16, policy_kwargs={"net_arch": [16]}, **extra)
    model.learn(250)
    expected = dry_count(preset, 250, learning_starts=model.learning_starts, scale=0.02, **extra)
    assert model_gradient_count(model) == expected
    assert expected.total > 0


def test_unknown_preset() -> None:
    with pytest.raises(ValueError, match=r"preset must be one of .* got 'dqn'"):
        make_model("dqn", "Pendulum-v1")


def test_scale_shrinks_a_presets_update_counts_and_keeps_its_other_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    stopping = {"tolerance": 0.05, "patience": 10_000, "check_freq": 1_000, "lag": 10_000}
    monkeypatch.setitem(PRESETS, "rule", Preset("rule", "a stop rule", "speq", early_stopping=stopping))
    model = make_model("rule", "Pendulum-v1", scale=0.57)
    # int(10_000 * 0.57) is 5,699: the lag is 10 checks of the scaled check_freq, not a rounded product
    assert model.early_stopping == EarlyStopping(tolerance=0.05, patience=5_699, check_freq=570, lag=5_700)
    assert stopping["patience"] == 10_000  # the preset itself is untouched


def test_speq_converged_is_the_setting_the_offline_study_chose() -> None:
    # docs/adaptive.md, "How the settings are chosen": the change over 10,000 updates under 1% for 2,000 updates
    model = make_model("speq_converged", "Hopper-v5")
    chosen = EarlyStopping(tolerance=0.01, patience=2_000, check_freq=1_000, lag=10_000)
    assert model.early_stopping == chosen
    assert model.stabilization_steps == 75_000  # N stays the paper's, as the maximum


def test_effective_paths_say_which_updates_a_preset_takes() -> None:
    """What a run records beside its CSV: DroQ's online loss is compiled on CPU, SPEQ's (UTD 1) is not."""
    droq = make_model("droq", "Pendulum-v1", policy_kwargs={"net_arch": [8]})
    speq = make_model("speq", "Pendulum-v1", policy_kwargs={"net_arch": [8]})
    plain = make_model(
        "speq", "Pendulum-v1", policy_kwargs={"net_arch": [8], "dropout_rate": 0.0}, stabilization_impl="reference"
    )
    assert isinstance(droq, SPEQ) and isinstance(speq, SPEQ) and isinstance(plain, SPEQ)
    assert droq.effective_paths()["online_compile"] is True and speq.effective_paths()["online_compile"] is False
    assert speq.effective_paths() == {
        "phase_path": "fast",
        "phase_fallback": None,
        "phase_compile": True,  # N = 75,000 on CPU
        "online_compile": False,
        "dropout_method": "sparse",
    }
    assert plain.effective_paths()["phase_path"] == "reference" and plain.effective_paths()["dropout_method"] == "none"
    sde = make_model("speq", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, use_sde=True)
    assert isinstance(sde, SPEQ) and sde.effective_paths()["phase_fallback"] == "use_sde=True"


def test_crossq_presets_are_sb3_contribs_class_with_its_defaults() -> None:
    """CrossQ runs through sb3-contrib's own code and defaults; only the random warm-up is the harness's."""
    from sb3_contrib import CrossQ

    library = CrossQ("MlpPolicy", "Pendulum-v1")
    model = make_model("crossq", "Hopper-v5")
    small = make_model("crossq_small", "Hopper-v5")
    assert type(model) is CrossQ and type(small) is CrossQ
    assert model.learning_starts == small.learning_starts == 5_000  # the library's is 100
    assert model.policy_delay == library.policy_delay == 3 and model.learning_rate == library.learning_rate == 1e-3
    assert model.target_entropy == -3.0  # -|A| (sb3-contrib's "auto"), not the MBPO entropies of the other presets
    assert model.policy.net_arch == library.policy.net_arch == {"pi": [256, 256], "qf": [1024, 1024]}
    assert small.policy.net_arch == {"pi": [256, 256], "qf": [256, 256]}
    assert model.critic.optimizer.defaults["betas"] == (0.5, 0.999)
    assert model.policy.batch_norm_params == library.policy.batch_norm_params


def test_crossq_gradient_steps_count_two_critics_and_every_third_actor_update() -> None:
    model = make_model("crossq_small", "Pendulum-v1", learning_starts=100, policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(400)
    counted = model_gradient_count(model)
    assert counted.critic_updates == 300 and counted.actor_updates == 100
    assert counted.total == dry_count("crossq_small", 400, learning_starts=100).total == 2 * 300 + 100


def test_class_defaults_are_generic_and_per_env_settings_come_from_presets() -> None:
    plain = SPEQ("MlpPolicy", "Hopper-v5")
    paper = make_model("speq", "Hopper-v5")
    assert (plain.learning_starts, plain.stabilization_freq, plain.stabilization_steps) == (5_000, 10_000, 75_000)
    assert plain.target_entropy == -3.0 and plain.critic.dropout_rate == 0.01  # SB3's -dim(A), a generic rate
    assert paper.target_entropy == -1.0 and paper.critic.dropout_rate == 1e-4  # MBPO's entropy, DroQ's table


def test_smr_presets_follow_the_smr_reference_code() -> None:
    for name in ("smr_sac", "smr_redq"):
        model = make_model(name, "Hopper-v5")
        assert model.target_entropy == -3.0  # -|A|, not MBPO's -1
        assert model.exploration == "mean"
        assert np.allclose(model.action_noise._sigma, 0.1)
