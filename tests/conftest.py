from __future__ import annotations

import os

# one thread in every process the tests start (examples, the harness, RL Zoo): the suite runs two
# test processes at once (pytest -n 2) on two cores, and more threads than cores only wait for each other
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

#: tiny networks keep the suite fast; the algorithm does not depend on the width
TINY = {"net_arch": [32, 32]}


class DictObsPendulum(gym.ObservationWrapper):
    """Pendulum with a Dict observation, to exercise ``MultiInputPolicy``."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        box = env.observation_space
        assert isinstance(box, spaces.Box)
        self.observation_space = spaces.Dict(
            {
                "angle": spaces.Box(box.low[:2], box.high[:2], dtype=np.float32),
                "velocity": spaces.Box(box.low[2:], box.high[2:], dtype=np.float32),
            }
        )

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        return {"angle": observation[:2], "velocity": observation[2:]}


@pytest.fixture(autouse=True)
def _single_thread() -> None:
    # Determinism and comparable speed across CI machines
    th.set_num_threads(1)


def tiny_kwargs(**overrides: object) -> dict:
    """SPEQ keyword arguments for a test run of a few hundred steps."""
    kwargs: dict = {
        "learning_starts": 50,
        "batch_size": 32,
        "stabilization_freq": 100,
        "stabilization_steps": 20,
        "policy_kwargs": dict(TINY),
        "seed": 0,
    }
    kwargs.update(overrides)
    return kwargs
