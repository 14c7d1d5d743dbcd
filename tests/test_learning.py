"""
SPEQ must earn its return: on Pendulum-v1 after 3,000 env steps it reaches a score SAC does not.

Calibration (``benchmarks/pendulum_check.py``, 2-core Xeon, torch 2.13 CPU, one thread; mean return
of 10 deterministic episodes): SAC with the same settings and env steps scored -1029, -822, -850,
-767, -1029 for seeds 0-4; SPEQ (F = 500, N = 1,500) scored -167, -184, -109, -188, -128 (see
docs/speq.md). -400 sits well above every SAC run and well below every SPEQ run.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_speq import SPEQ

THRESHOLD = -400.0
SETTINGS = {"learning_starts": 500, "seed": 0, "policy_kwargs": {"net_arch": [64, 64]}}


def mean_return(model: SAC) -> float:
    mean, _ = evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=10, deterministic=True)
    return float(mean)


def test_speq_learns_pendulum_in_3000_steps(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/speq.md's example, run as written: these settings, a progress bar, a verbose line per phase."""
    from tests.test_docs_examples import example

    monkeypatch.chdir(tmp_path)  # the example saves its model
    namespace: dict = {}
    exec(example("speq.md", 0), namespace)
    model = namespace["model"]
    assert (model.learning_starts, model.seed, model.policy_kwargs["net_arch"]) == (500, 0, [64, 64])
    assert (model.stabilization_freq, model.stabilization_steps, model.num_timesteps) == (500, 1_500, 3_000)
    assert model.n_stabilization_phases == 6
    assert mean_return(model) > THRESHOLD


@pytest.mark.slow
def test_sac_does_not_reach_the_threshold_in_3000_steps() -> None:
    # the other half of the claim, kept out of the default run to save CI time
    model = SAC("MlpPolicy", "Pendulum-v1", **SETTINGS)  # type: ignore[arg-type]
    model.learn(3_000)
    assert mean_return(model) < THRESHOLD


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_speq_learns_pendulum_other_seeds(seed: int) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", stabilization_freq=500, stabilization_steps=1_500, **{**SETTINGS, "seed": seed})
    model.learn(3_000)
    assert mean_return(model) > THRESHOLD
