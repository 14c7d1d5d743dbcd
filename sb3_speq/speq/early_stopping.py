"""Adaptive stabilization (not in the paper; docs/adaptive.md): its settings and the checks of one phase."""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.utils import obs_as_tensor

from sb3_speq.common.buffers import take_rows, transitions
from sb3_speq.speq import losses
from sb3_speq.speq.checks import check_choice, check_number
from sb3_speq.speq.losses import NonFiniteLoss, td_target

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ

METRICS = ("td", "policy", "converged")
#: the convergence rule's probe batch: buffer transitions whose values are followed through the phase
PROBE_SIZE = 4_096
#: the validation set holds at least this many transitions (5 batches of 256, as the authors' code)
VALIDATION_MIN = 1_280
#: and at most this many, which keeps a check cheap next to the updates between two checks
VALIDATION_MAX = 20_000
#: transitions per forward pass of a check
_CHUNK = 8_192


@dataclass(frozen=True)
class EarlyStopping:
    """
    Adaptive stabilization (not in the paper): stop a phase before N updates, N staying the maximum.
    ``SPEQ(..., early_stopping=...)`` takes it or a dict of its fields. Two rules:

    - ``metric="td"`` or ``"policy"``: stop once a held-out validation metric has not improved for
      ``patience`` updates, and restore the critics of its best check;
    - ``metric="converged"``: stop once the critics have converged, when their values on a fixed probe
      batch of the buffer have moved by less than ``tolerance`` (relative) between checks for
      ``patience`` updates; nothing is held out, nothing restored.

    :param patience: stop after this many updates without improvement (``"converged"``: under the tolerance)
    :param check_freq: updates between two checks
    :param min_steps: a warm-up: no stop within it, and no check within it can be the best
    :param min_delta: (td, policy) the relative improvement that counts: ``best - value > min_delta * |best|``
    :param metric: ``"td"`` (the critics' TD error against the phase's own target), ``"policy"`` (the policy
        loss, as the authors' code), both on the validation set, or ``"converged"``
    :param val_fraction: (td, policy) share of the buffer held out (1,280 to 20,000 transitions, at most half)
    :param restore_best: (td, policy) restore the critics and targets of the best check when a phase ends
    :param tolerance: (converged) the relative change of the probe batch's values between two checks,
        ``mean |Q_k - Q_(k-1)| / mean |Q_k|``, under which the critics count as converged
    :param lag: (converged) measure the change against the values this many updates earlier (a multiple of
        ``check_freq``; ``None``: the last check's). A longer lag sees the critics' drift, which grows with
        it, above their update-to-update jitter, which does not (docs/adaptive.md)
    """

    patience: int
    check_freq: int = 1_000
    min_steps: int = 0
    min_delta: float = 0.0
    metric: str = "td"
    val_fraction: float = 0.05
    restore_best: bool = True
    tolerance: float = 0.01
    lag: int | None = None

    def __post_init__(self) -> None:
        check_number("early_stopping.patience", self.patience, 1, integer=True)
        check_number("early_stopping.check_freq", self.check_freq, 1, integer=True)
        check_number("early_stopping.min_steps", self.min_steps, 0, integer=True)
        check_number("early_stopping.min_delta", self.min_delta, 0)
        check_number("early_stopping.val_fraction", self.val_fraction, 0, 0.5, open_low=True)
        check_choice("early_stopping.metric", self.metric, METRICS)
        check_choice("early_stopping.restore_best", self.restore_best, (True, False))
        check_number("early_stopping.tolerance", self.tolerance, 0, open_low=True)
        if self.lag is not None:
            check_number("early_stopping.lag", self.lag, 1, integer=True)
            if self.lag % self.check_freq:
                raise ValueError(
                    f"early_stopping.lag must be a multiple of early_stopping.check_freq ({self.check_freq}), got {self.lag}"
                )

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
            raise ValueError(f"early_stopping: unknown field(s) {unknown}; the fields are {names}")
        if "patience" not in value:
            raise ValueError(f"early_stopping needs a patience, got {value!r}")
        return cls(**value)


@dataclass(frozen=True)
class ValidationStats:
    """
    Early stopping's figures for one phase (:attr:`PhaseStats.validation <sb3_speq.speq.phase.PhaseStats>`).

    :param metric: the validation metric
    :param first: its value before the first update
    :param best: its best value after the warm-up (NaN: the phase ended within it)
    :param last: its value at the last check
    :param best_step: the updates made at the best check (``None``: none after the warm-up)
    :param checks: the checks made
    :param stopped_early: whether the phase stopped before N
    :param restored: whether the critics and targets of the best check were restored
    :param seconds: wall time spent validating
    """

    metric: str
    first: float
    best: float
    last: float
    best_step: int | None
    checks: int
    stopped_early: bool
    restored: bool
    seconds: float


@dataclass
class PhaseValidation:
    """
    One phase's validation: the held-out positions, what the metric needs of them, the curve so far.

    :param model: the SPEQ model at the start of the phase
    :param settings: the early-stopping settings
    :param n_updates: the most updates the phase can make (N)
    """

    model: SPEQ
    settings: EarlyStopping
    n_updates: int
    positions: np.ndarray = field(init=False)
    curve: list[tuple[int, float]] = field(default_factory=list)
    best: float = math.inf
    best_step: int = 0
    stop_reason: str = "max_updates"
    #: wall seconds spent validating: drawing the set, the checks, keeping and restoring the best
    seconds: float = 0.0
    _best_state: list[th.Tensor] | None = None

    def __post_init__(self) -> None:
        start = time.perf_counter()
        buffer = self.model.replay_buffer
        assert isinstance(buffer, ReplayBuffer | DictReplayBuffer)  # checked with the model's arguments
        filled = buffer.size()
        drawable = np.arange(filled)
        if buffer.full and buffer.optimize_memory_usage:  # SB3 never samples pos: its next observation is overwritten
            drawable = np.delete(drawable, buffer.pos)
        # the floor, the cap and the fraction count transitions, n_envs per position
        n_envs = buffer.n_envs
        wanted = max(int(self.settings.val_fraction * len(drawable)), -(-VALIDATION_MIN // n_envs))
        size = min(wanted, VALIDATION_MAX // n_envs, len(drawable) // 2)
        if size < 1:
            raise RuntimeError(f"early stopping needs at least 2 filled buffer positions, got {len(drawable)}")
        self.positions = np.sort(np.random.choice(drawable, size=size, replace=False))
        #: positions the phase may train on: the complement of the validation set
        self.train_positions = np.setdiff1d(drawable, self.positions, assume_unique=True)
        self._data = self._gather(buffer)
        self.seconds += time.perf_counter() - start

    @th.no_grad()
    def _gather(self, buffer: ReplayBuffer | DictReplayBuffer) -> list[dict[str, Any]]:
        model = self.model
        if getattr(buffer, "n_steps", 1) > 1:  # n-step returns: the targets the phase trains on (SB3's own sampler)
            rng = np.random.get_state()  # its draw of one env per position must not shift the run's stream
            samples: Any = buffer._get_samples(self.positions, env=model._vec_normalize_env)
            np.random.set_state(rng)
            data = {
                "obs": samples.observations.cpu().numpy(),
                "next_obs": samples.next_observations.cpu().numpy(),
                "actions": samples.actions.cpu().numpy(),
                "rewards": samples.rewards.cpu().numpy(),
            }
            discounts = (samples.discounts * (1 - samples.dones)).cpu().numpy()
        else:
            pos = np.repeat(self.positions, buffer.n_envs)
            env = np.tile(np.arange(buffer.n_envs), len(self.positions))
            data = transitions(buffer, pos, env, model._vec_normalize_env)
            discounts = model.gamma * (1.0 - data["dones"])
        stored = {"buffer_actions": data["actions"], "rewards": data["rewards"], "discounts": discounts.reshape(-1, 1)}
        chunks = []
        for start in range(0, len(discounts), _CHUNK):
            part = slice(start, start + _CHUNK)
            chunk: dict[str, Any] = {k: th.as_tensor(v[part], device=model.device).float() for k, v in stored.items()}
            chunk["obs"] = obs_as_tensor(take_rows(data["obs"], part), model.device)
            chunk["next_obs"] = obs_as_tensor(take_rows(data["next_obs"], part), model.device)
            # drawn once per phase: the actor is frozen, so every check sees the same actions
            chunk["next_actions"], next_log_prob = model.actor.action_log_prob(chunk["next_obs"])
            chunk["actions"], log_prob = model.actor.action_log_prob(chunk["obs"])
            chunk["next_log_prob"] = next_log_prob.reshape(-1, 1)
            chunk["log_prob"] = log_prob.reshape(-1, 1)
            chunks.append(chunk)
        return chunks

    @th.no_grad()
    def metric(self) -> float:
        """The validation metric now, with dropout off in every critic (modes are restored)."""
        critic = self.model.critic
        target = self.model.critic_target
        ent_coef = self.model.current_ent_coef()
        modes = (critic.training, target.training)
        critic.set_training_mode(False)
        target.set_training_mode(False)
        total = 0.0
        try:
            for chunk in self._data:
                if self.settings.metric == "td":
                    next_q = th.stack(target(chunk["next_obs"], chunk["next_actions"]))
                    target_q = td_target(chunk["rewards"], chunk["discounts"], next_q, chunk["next_log_prob"], ent_coef, None)
                    value = losses.critic_loss(th.stack(critic(chunk["obs"], chunk["buffer_actions"])), target_q)
                else:
                    q = th.stack(critic(chunk["obs"], chunk["actions"])).mean(dim=0)
                    value = (ent_coef * chunk["log_prob"] - q).mean()
                total += float(value) * len(chunk["rewards"])
        finally:
            critic.set_training_mode(modes[0])
            target.set_training_mode(modes[1])
        return total / sum(len(chunk["rewards"]) for chunk in self._data)

    def check(self, step: int) -> bool:
        """Record the metric after ``step`` updates of the phase; return whether the phase should stop."""
        start, value = time.perf_counter(), self.metric()
        if not math.isfinite(value):
            raise NonFiniteLoss(
                f"held-out validation {self.settings.metric} is {value} after {step} updates (a non-finite reward or "
                "observation in the buffer?)"
            )
        self.curve.append((step, value))
        s = self.settings
        eligible = step >= s.min_steps  # within the warm-up no check can be the best (to restore) or stop the phase
        if eligible and (not math.isfinite(self.best) or self.best - value > s.min_delta * abs(self.best)):
            self.best = value
            self.best_step = step
            if s.restore_best:
                self._best_state = [p.detach().clone() for p in self._params()]
        self.seconds += time.perf_counter() - start
        if eligible and step - self.best_step >= s.patience and step < self.n_updates:
            self.stop_reason = "plateau"
        return self.stop_reason == "plateau"

    def _params(self) -> list[th.Tensor]:
        return [*self.model.critic.parameters(), *self.model.critic_target.parameters()]

    @th.no_grad()
    def finish(self, step: int) -> ValidationStats:
        """End of the phase after ``step`` updates: restore the best critics and targets if asked (and if not the last)."""
        start = time.perf_counter()
        restored = self._best_state is not None and self.best_step != step
        if restored:
            for param, saved in zip(self._params(), self._best_state or ()):
                param.copy_(saved)
        self._best_state = None
        self.seconds += time.perf_counter() - start
        found = math.isfinite(self.best)
        return ValidationStats(
            metric=self.settings.metric,
            first=self.curve[0][1],
            best=self.best if found else math.nan,
            last=self.curve[-1][1],
            best_step=self.best_step if found else None,
            checks=len(self.curve),
            stopped_early=self.stop_reason == "plateau",
            restored=restored,
            seconds=self.seconds,
        )


class ConvergenceCheck:
    """
    One phase's convergence rule (``metric="converged"``): every ``check_freq`` updates, the mean absolute
    change of the critics' values (dropout off, mean over critics) on a fixed probe batch of the buffer since
    the last check (or over ``lag`` updates), relative to their mean magnitude. The phase trains on the whole
    buffer.

    :param model: the SPEQ model at the start of the phase
    :param settings: the early-stopping settings
    :param n_updates: the most updates the phase can make (N)
    """

    #: the phase draws from every position
    train_positions = None

    def __init__(self, model: SPEQ, settings: EarlyStopping, n_updates: int):
        start = time.perf_counter()
        self.model = model
        self.settings = settings
        self.n_updates = n_updates
        buffer = model.replay_buffer
        assert isinstance(buffer, ReplayBuffer | DictReplayBuffer)  # checked with the model's arguments
        filled = buffer.size()
        pos = np.random.randint(0, filled, size=min(PROBE_SIZE, filled * buffer.n_envs))
        env = np.random.randint(0, buffer.n_envs, size=len(pos))
        data = transitions(buffer, pos, env, model._vec_normalize_env)
        self._obs = obs_as_tensor(data["obs"], model.device)
        self._actions = th.as_tensor(data["actions"], device=model.device).float().reshape(len(pos), -1)
        # the values at the last lag / check_freq + 1 checks: the oldest is what the change is measured against
        lag = settings.lag or settings.check_freq
        self._history: deque[th.Tensor] = deque(maxlen=lag // settings.check_freq + 1)
        self.curve: list[tuple[int, float]] = []
        self._under_since: int | None = None
        self._last_step = 0
        self.stopped = False
        self.seconds = time.perf_counter() - start

    @th.no_grad()
    def check(self, step: int) -> bool:
        """Measure the change after ``step`` updates of the phase; return whether the phase should stop."""
        start = time.perf_counter()
        critic = self.model.critic
        was_training = critic.training
        critic.set_training_mode(False)
        try:
            values = th.stack(critic(self._obs, self._actions)).mean(dim=0)
        finally:
            critic.set_training_mode(was_training)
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

    def finish(self, step: int) -> ValidationStats:
        """End of the phase after ``step`` updates: the critics stay as they are."""
        changes = [change for _, change in self.curve]
        best = min(self.curve, key=lambda point: point[1]) if self.curve else None
        return ValidationStats(
            metric="converged",
            first=changes[0] if changes else math.nan,
            best=best[1] if best is not None else math.nan,
            last=changes[-1] if changes else math.nan,
            best_step=best[0] if best is not None else None,
            checks=len(self.curve),
            stopped_early=self.stopped,
            restored=False,
            seconds=self.seconds,
        )


#: what checks one adaptive phase
PhaseCheck = PhaseValidation | ConvergenceCheck


def phase_check(model: SPEQ, settings: EarlyStopping, n_updates: int) -> PhaseCheck:
    """The check of one phase that ``settings`` asks for: a held-out validation metric or the convergence rule."""
    if settings.metric == "converged":
        return ConvergenceCheck(model, settings, n_updates)
    return PhaseValidation(model, settings, n_updates)
