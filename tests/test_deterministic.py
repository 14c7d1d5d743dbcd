"""A seed fixes the whole run: env steps, online updates, dropout masks and phases."""

from __future__ import annotations

import torch as th

from sb3_speq import SPEQ
from tests.conftest import tiny_kwargs


def run(seed: int) -> list[th.Tensor]:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(seed=seed, policy_kwargs={"net_arch": [32], "dropout_rate": 0.1}))
    model.learn(250)
    return [p.detach().clone() for p in model.policy.parameters()]


def test_same_seed_same_parameters() -> None:
    first, second = run(3), run(3)
    for a, b in zip(first, second):
        assert th.equal(a, b)


def test_different_seed_different_parameters() -> None:
    assert any(not th.equal(a, b) for a, b in zip(run(3), run(4)))
