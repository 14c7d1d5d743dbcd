"""Transitions of an SB3 replay buffer at chosen (position, env) pairs, as its sampler reads them."""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize


def take_rows(array: np.ndarray | dict[str, np.ndarray], part: slice) -> np.ndarray | dict[str, np.ndarray]:
    """The rows ``part`` of an array, or of every array of a dict (observations of a ``Dict`` space)."""
    return array[part] if isinstance(array, np.ndarray) else {k: v[part] for k, v in array.items()}


def transitions(
    buffer: ReplayBuffer | DictReplayBuffer, pos: np.ndarray, env: np.ndarray, vec_normalize: VecNormalize | None = None
) -> dict[str, Any]:
    """
    :param buffer: SB3's ``ReplayBuffer`` (``optimize_memory_usage`` too) or ``DictReplayBuffer``
    :param pos: buffer positions
    :param env: the env index of each position
    :param vec_normalize: normalise observations and rewards with it, as ``buffer.sample(env=...)`` does
    :return: ``obs``, ``actions``, ``rewards`` ``(n, 1)``, ``dones`` (0 at a time-limit truncation) and ``next_obs``
    """

    def take(array: np.ndarray | dict[str, np.ndarray], at: np.ndarray = pos) -> Any:
        return {k: v[at, env] for k, v in array.items()} if isinstance(array, dict) else array[at, env]

    obs = take(buffer.observations)
    if buffer.optimize_memory_usage:  # the next observation is the next position's
        next_obs = take(buffer.observations, (pos + 1) % buffer.buffer_size)
    else:
        next_obs = take(buffer.next_observations)
    rewards = buffer.rewards[pos, env].reshape(-1, 1)
    if vec_normalize is not None:
        obs, next_obs = vec_normalize.normalize_obs(obs), vec_normalize.normalize_obs(next_obs)
        rewards = vec_normalize.normalize_reward(rewards)
    dones = buffer.dones[pos, env] * (1.0 - buffer.timeouts[pos, env])
    return {"obs": obs, "actions": buffer.actions[pos, env], "rewards": rewards, "dones": dones, "next_obs": next_obs}
