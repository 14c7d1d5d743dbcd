"""Adaptive stabilization (not in the paper; docs/adaptive.md): the convergence rule's settings and its check."""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecNormalize

from sb3_speq.common.buffers import transitions
from sb3_speq.common.checks import NonFiniteLoss, check_number

#: the probe batch: buffer transitions whose values are followed through the phase
PROBE_SIZE = 4_096
#: the held-out rule's fields, retired with it (docs/adaptive.md, "What did not work")
RETIRED_FIELDS = ("metric", "min_delta", "val_fraction", "restore_best")


@dataclass(frozen=True)
class EarlyStopping:
    """
    Adaptive stabilization (not in the paper): a phase stops before N updates, N staying the maximum, once the
    critics have converged, when their values on a fixed probe batch of the buffer have moved by less than
    ``tolerance`` (relative) for ``patience`` updates. Nothing is held out, nothing restored.
    ``SPEQ(..., early_stopping=...)`` takes it or a dict of its fields.

    :param patience: stop after this many updates with every check under the tolerance
    :param check_freq: updates between two checks
    :param min_steps: a warm-up: no stop within it
    :param tolerance: the relative change of the probe batch's values between two checks,
        ``mean |Q_k - Q_(k-1)| / mean |Q_k|``, under which the critics count as converged
    :param lag: measure the change against the values this many updates earlier (a multiple of ``check_freq``;
        ``None``: the last check's). A longer lag sees the critics' drift, which grows with it, above their
        update-to-update jitter, which does not (docs/adaptive.md)
    """

    patience: int
    check_freq: int = 1_000
    min_steps: int = 0
    tolerance: float = 0.01
    lag: int | None = None

    def __post_init__(self) -> None:
        check_number("early_stopping.patience", self.patience, 1, integer=True)
        check_number("early_stopping.check_freq", self.check_freq, 1, integer=True)
        check_number("early_stopping.min_steps", self.min_steps, 0, integer=True)
        check_number("early_stopping.tolerance", self.tolerance, 0, open_low=True)
        if self.lag is not None:
            check_number("early_stopping.lag", self.lag, 1, integer=True)
            if self.lag % self.check_freq:
                raise ValueError(
                    f"early_stopping.lag must be a multiple of early_stopping.check_freq ({self.check_freq}), got {self.lag}"
                )

    def __setstate__(self, state: dict[str, Any]) -> None:
        metric = state.pop("metric", "converged")
        if metric != "converged":  # a model saved with the held-out rule
            raise ValueError(
                f"early_stopping: the model was saved with metric={metric!r}, the held-out rule, which is retired "
                "(docs/adaptive.md); load it with custom_objects={'early_stopping': None} (fixed N) or with "
                "custom_objects={'early_stopping': EarlyStopping(patience=...)} (the convergence rule)"
            )
        for key, value in state.items():
            if key not in RETIRED_FIELDS:
                object.__setattr__(self, key, value)

    @classmethod
    def parse(cls, value: EarlyStopping | dict[str, Any] | None) -> EarlyStopping | None:
        """The settings from ``None`` (the paper's fixed N), an :class:`EarlyStopping` or a dict of its fields."""
        if value is None or isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"early_stopping must be None, an EarlyStopping or a dict of its fields, got {value!r}")
        names = [f.name for f in fields(cls)]
        unknown = [k for k in value if k not in names]  # in the order given: a key may be any object
        if unknown:
            retired = [k for k in unknown if k in RETIRED_FIELDS]
            why = f" ({retired} belong to the held-out rule, which is retired: docs/adaptive.md)" if retired else ""
            raise ValueError(f"early_stopping: unknown field(s) {unknown}{why}; the fields are {names}")
        if "patience" not in value:
            raise ValueError(f"early_stopping needs a patience, got {value!r}")
        return cls(**value)


@dataclass(frozen=True)
class ConvergenceStats:
    """
    The convergence rule's figures for one phase (:attr:`PhaseStats.convergence <sb3_speq.common.phase.PhaseStats>`).

    :param first: the first change measured (NaN: none, no check had the lag's updates behind it)
    :param best: the smallest change measured
    :param last: the last change measured
    :param best_step: the updates made at the smallest change (``None``: none measured)
    :param checks: the changes measured
    :param stopped_early: whether the phase stopped before N
    :param seconds: wall time spent checking
    """

    first: float
    best: float
    last: float
    best_step: int | None
    checks: int
    stopped_early: bool
    seconds: float


class ConvergenceCheck:
    """
    One phase's convergence rule: every ``check_freq`` updates, the mean absolute change of the critics' values
    (dropout off, mean over critics) on a fixed probe batch of the buffer since the last check (or over ``lag``
    updates), relative to their mean magnitude.

    :param critic: the critics the phase trains
    :param buffer: the replay buffer the probe batch is drawn from
    :param vec_normalize: normalise the probe batch with it, as the buffer's sampler does
    :param settings: the rule's settings
    :param n_updates: the most updates the phase can make (N)
    """

    def __init__(
        self,
        critic: BaseModel,
        buffer: ReplayBuffer,
        vec_normalize: VecNormalize | None,
        settings: EarlyStopping,
        n_updates: int,
    ):
        start = time.perf_counter()
        self.critic = critic
        self.settings = settings
        self.n_updates = n_updates
        filled = buffer.size()
        pos = np.random.randint(0, filled, size=min(PROBE_SIZE, filled * buffer.n_envs))
        env = np.random.randint(0, buffer.n_envs, size=len(pos))
        data = transitions(buffer, pos, env, vec_normalize)
        device = critic.device
        self._obs = obs_as_tensor(data["obs"], device)
        self._actions = th.as_tensor(data["actions"], device=device).float().reshape(len(pos), -1)
        # the values at the last lag / check_freq + 1 checks: the oldest is what the change is measured against
        lag = settings.lag or settings.check_freq
        self._history: deque[th.Tensor] = deque(maxlen=lag // settings.check_freq + 1)
        self.curve: list[tuple[int, float]] = []
        self._under_since: int | None = None
        self._last_step = 0
        self.stopped = False
        self.seconds = time.perf_counter() - start
        self.check(0)  # the values the first change is measured against

    @th.no_grad()
    def check(self, step: int) -> bool:
        """Measure the change after ``step`` updates of the phase; return whether the phase should stop."""
        start = time.perf_counter()
        was_training = self.critic.training
        self.critic.set_training_mode(False)
        try:
            values = th.stack(self.critic(self._obs, self._actions)).mean(dim=0)
        finally:
            self.critic.set_training_mode(was_training)
        s = self.settings
        self._history.append(values)
        if len(self._history) == self._history.maxlen:
            earlier = self._history[0]
            change = float((values - earlier).abs().mean() / values.abs().mean().clamp_min(1e-8))
            if not math.isfinite(change):
                raise NonFiniteLoss(f"the critics' change on the probe batch is {change} after {step} updates")
            self.curve.append((step, change))
            # the first update from which every check has stayed under the tolerance
            under = change < s.tolerance
            self._under_since = (self._last_step if self._under_since is None else self._under_since) if under else None
        self._last_step = step
        self.seconds += time.perf_counter() - start
        if self._under_since is None or step < s.min_steps or step >= self.n_updates:
            return False
        self.stopped = step - self._under_since >= s.patience
        return self.stopped

    def finish(self) -> ConvergenceStats:
        """The rule's figures at the end of the phase (the critics stay as they are)."""
        changes = [change for _, change in self.curve] or [math.nan]
        best_step, best = min(self.curve, key=lambda point: point[1]) if self.curve else (None, math.nan)
        return ConvergenceStats(changes[0], best, changes[-1], best_step, len(self.curve), self.stopped, self.seconds)
