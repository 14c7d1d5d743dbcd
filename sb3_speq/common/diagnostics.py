"""The critics' Q-bias: their estimate on the buffer's last episodes against the returns that followed (Section 3)."""

from __future__ import annotations

import itertools
import math
from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecNormalize

from sb3_speq.common.buffers import take_rows, transitions

#: a truncated episode's last states are dropped until the missing tail weighs at most this (gamma^k)
TAIL_WEIGHT = 0.05


def _last_episodes(buffer: Any, n_episodes: int, gamma: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The buffer positions, env indices and discounted returns of each env's last complete episodes."""
    margin = math.ceil(math.log(TAIL_WEIGHT) / math.log(gamma)) if 0.0 < gamma < 1.0 else 0
    order = np.roll(np.arange(buffer.buffer_size), -buffer.pos) if buffer.full else np.arange(buffer.pos)  # oldest first
    episodes = []
    for env in range(buffer.n_envs):
        ends = np.flatnonzero(buffer.dones[order, env] > 0)
        # the first episode of a wrapped buffer may have lost its start: it begins after an end
        starts = np.concatenate([[0], ends[:-1] + 1])
        if buffer.full:
            starts, ends = starts[1:], ends[1:]
        for start, end in list(zip(starts, ends))[-n_episodes:]:
            idx = order[start : end + 1]
            rewards = buffer.rewards[idx, env].astype(np.float64)
            # G_t = r_t + gamma G_(t+1), from the episode's end
            discounted = np.array(list(itertools.accumulate(rewards[::-1], lambda g, r: r + gamma * g)))[::-1]
            keep = len(idx) - (margin if buffer.timeouts[idx[-1], env] > 0 else 0)
            if keep > 0:
                episodes.append((idx[:keep], np.full(keep, env), discounted[:keep]))
    return episodes


class CriticModel(Protocol):
    """What :func:`q_bias` reads of a model (SB3's SAC, SPEQ, or anything with these)."""

    @property
    def replay_buffer(self) -> ReplayBuffer | None: ...

    @property
    def _vec_normalize_env(self) -> VecNormalize | None: ...

    @property
    def gamma(self) -> float: ...

    @property
    def critic(self) -> BaseModel: ...

    @property
    def device(self) -> th.device: ...


def q_bias(model: CriticModel, n_episodes: int = 10, chunk: int = 65_536) -> dict[str, float]:
    """
    The critics' estimate (dropout off) on the last ``n_episodes`` complete episodes of the replay
    buffer against their discounted Monte-Carlo returns. The last states of an episode cut by a time
    limit are left out until the missing tail weighs at most ``TAIL_WEIGHT`` (299 for ``gamma = 0.99``).

    :param model: a SAC or SPEQ model with a replay buffer
    :param n_episodes: episodes (per env, newest first) to use
    :param chunk: states per forward pass
    :return: ``q_mean`` (mean over critics and states), ``q_min`` (minimum over critics), ``mc_return``, ``bias``
        (``q_mean - mc_return``), ``normalized_bias`` (``bias / |mc_return|``, RedQ's) and ``n_states``; all NaN
        (``n_states`` 0) with no complete episode in the buffer or with ``VecNormalize``
    """
    nan = {"q_mean": math.nan, "q_min": math.nan, "mc_return": math.nan, "bias": math.nan, "normalized_bias": math.nan}
    buffer = model.replay_buffer
    if buffer is None or buffer.size() == 0 or model._vec_normalize_env is not None:
        return {**nan, "n_states": 0.0}
    episodes = _last_episodes(buffer, n_episodes, float(model.gamma))
    if not episodes:
        return {**nan, "n_states": 0.0}
    row_idx, env_idx, mc = (np.concatenate(column) for column in zip(*episodes))
    q = _values(model.critic, transitions(buffer, row_idx, env_idx), model.device, chunk)
    q_mean, q_min = q.mean(dim=0).flatten().cpu().numpy(), q.min(dim=0).values.flatten().cpu().numpy()
    mc_mean = float(mc.mean())
    bias = float(q_mean.mean() - mc_mean)
    return {
        "q_mean": float(q_mean.mean()),
        "q_min": float(q_min.mean()),
        "mc_return": mc_mean,
        "bias": bias,
        "normalized_bias": bias / abs(mc_mean) if mc_mean != 0 else math.nan,
        "n_states": float(len(row_idx)),
    }


@th.no_grad()
def _values(critic: BaseModel, data: dict[str, Any], device: th.device, chunk: int) -> th.Tensor:
    """``(n_critics, n, 1)`` values of the transitions ``data`` with dropout off (the critic's mode restored)."""
    was_training = critic.training
    critic.set_training_mode(False)
    parts = []
    try:
        for begin in range(0, len(data["actions"]), chunk):
            part = slice(begin, begin + chunk)
            obs: Any = obs_as_tensor(take_rows(data["obs"], part), device)
            actions = th.as_tensor(data["actions"][part], device=device, dtype=th.float32)
            parts.append(th.stack(critic(obs, actions)))
    finally:
        critic.set_training_mode(was_training)
    return th.cat(parts, dim=1)
