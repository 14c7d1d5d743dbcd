"""
One stabilization phase (Algorithm 1 with G = N) on any SB3 off-policy algorithm's critics: its settings, the
update loop, the critics' optimizer step, the plain reference update and the phase's result. An algorithm may
give it a faster update (``PhaseModel.phase_paths``; SPEQ's frozen buffer, docs/performance.md).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_speq.common.checks import NonFiniteLoss
from sb3_speq.common.diagnostics import CriticModel, q_bias
from sb3_speq.common.early_stopping import ConvergenceCheck, ConvergenceStats, EarlyStopping

#: updates per block: the phase reads its losses (and checks them on GPU) once per block
BLOCK = 500
#: ``critic_loss_start`` / ``critic_loss_end`` average this many updates (fewer in a phase of under 1,000)
LOSS_WINDOW = 500


@dataclass(frozen=True)
class PhaseSettings:
    """
    What a phase reads of its model's settings, read once when the phase starts (``SPEQ.phase_settings``).

    :param n_updates: the paper's N (the most, with ``early_stopping``)
    :param batch_size: mini-batch size
    :param tau: the targets' Polyak coefficient
    :param gamma: the discount factor
    :param updates: ``"critic"`` (the paper), ``"critic_actor"`` or ``"actor"`` (ablations)
    :param impl: ``"fast"`` or ``"reference"``
    :param compile: ``torch.compile`` the fast path's loss: ``True``, ``False`` or ``"auto"``
    :param early_stopping: the convergence rule (``None``: N updates)
    :param n_target_critics: RedQ's target subset (``None``: every critic)
    :param use_sde: whether the actor uses gSDE (no fast path)
    :param target_update: Polyak-update the target critics after each update (``False``: the policy has none,
        as CrossQ's)
    """

    n_updates: int
    batch_size: int
    tau: float
    gamma: float
    updates: str = "critic"
    impl: str = "fast"
    compile: bool | str = "auto"
    early_stopping: EarlyStopping | None = None
    n_target_critics: int | None = None
    use_sde: bool = False
    target_update: bool = True


class PhasePolicy(Protocol):
    """What a phase reads of its model's policy (SPEQ's and CrossQ's alike)."""

    @property
    def actor(self) -> BaseModel: ...

    @property
    def critic(self) -> BaseModel: ...

    @property
    def device(self) -> th.device: ...

    def set_training_mode(self, mode: bool) -> None: ...


class FastUpdate(Protocol):
    """A faster phase update than :func:`reference_update`, the same in distribution (SPEQ's frozen buffer)."""

    @property
    def compiled(self) -> bool:
        """Whether its loss runs compiled (``False`` after a failed compilation)."""

    def step(self, check_finite: bool = True) -> th.Tensor: ...


class PhaseModel(CriticModel, Protocol):
    """
    What a phase reads of its model: the networks, the buffer, the two updates of the reference path, and the
    path its updates take (:meth:`phase_paths`, and :meth:`fast_update` when that is ``"fast"``).
    """

    @property
    def policy(self) -> PhasePolicy: ...

    def current_ent_coef(self) -> th.Tensor: ...

    def _critic_loss(self, replay_data: ReplayBufferSamples) -> th.Tensor: ...

    def _actor_update(self, replay_data: ReplayBufferSamples) -> None: ...

    def phase_paths(self, settings: PhaseSettings) -> dict[str, Any]: ...

    def fast_update(self, settings: PhaseSettings, compile: bool) -> FastUpdate: ...


def critic_step(
    loss: th.Tensor,
    optimizer: th.optim.Optimizer,
    params: Iterable[th.Tensor],
    target_params: Iterable[th.Tensor] | None,
    tau: float,
    check_finite: bool = True,
) -> float:
    """
    The critics' optimizer step on ``loss`` and, unless ``target_params`` is ``None``, the targets' soft update
    ``theta' <- (1 - tau) theta' + tau theta``: online training and every phase path take this step.

    :param check_finite: read the loss and raise :class:`NonFiniteLoss` before stepping if it is not finite
    :return: the loss's value if it was read, else NaN
    """
    value = loss.item() if check_finite else math.nan
    if check_finite and not math.isfinite(value):
        raise NonFiniteLoss(f"critic loss is {value}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    if target_params is not None:
        with th.no_grad():
            for target, param in zip(target_params, params):
                target.lerp_(param, tau)
    return value


@dataclass(frozen=True)
class PhaseStats(Mapping[str, float]):
    """
    What one stabilization phase did: returned by :meth:`SPEQ.stabilize`, given to
    :meth:`StabilizationCallback.on_phase_end` and logged as ``speq/phase_<name>``. A read-only mapping of those
    names to the figures (``stats["q_bias_before"]``, ``dict(stats)``), and the same figures as attributes.

    :param updates: updates made (N, or fewer when the convergence rule ended the phase)
    :param seconds: wall time of the phase
    :param compiled: whether the loss ran compiled
    :param critic_loss_start: the mean critic loss of the first ``min(500, updates // 2)`` updates (at least one)
    :param critic_loss_end: the same over the last updates
    :param q_bias_before: the critics' Q-bias before the phase (:func:`~sb3_speq.common.diagnostics.q_bias`)
    :param q_bias_after: and after it
    :param normalized_q_bias_before: the Q-bias divided by ``|mc_return|`` before the phase
    :param normalized_q_bias_after: and after it
    :param mc_return: the discounted Monte-Carlo return the Q-bias is measured against
    :param q_bias_states: the states the Q-bias is measured on (0: no complete episode outlasts the truncation
        margin, or ``VecNormalize``; the Q-bias figures are then NaN)
    :param convergence: the convergence rule's figures (``None`` without ``early_stopping``)
    """

    updates: int
    seconds: float
    compiled: bool
    critic_loss_start: float
    critic_loss_end: float
    q_bias_before: float
    q_bias_after: float
    normalized_q_bias_before: float
    normalized_q_bias_after: float
    mc_return: float
    q_bias_states: int
    convergence: ConvergenceStats | None = None

    @classmethod
    def empty(cls) -> PhaseStats:
        """What ``stabilize(0)`` returns: no update, every figure NaN."""
        nan = math.nan
        return cls(0, 0.0, False, nan, nan, nan, nan, nan, nan, nan, 0)

    def as_dict(self) -> dict[str, float]:
        """The figures by logged name (``speq/phase_<name>``), the convergence rule's as ``val_*`` and ``stopped_early``."""
        figures = {key: float(value) for key, value in asdict(self).items() if key != "convergence"}
        figures["updates_per_second"] = self.updates / self.seconds if self.seconds > 0 else 0.0
        for key, value in asdict(self.convergence).items() if self.convergence is not None else ():
            figures[key if key == "stopped_early" else f"val_{key}"] = math.nan if value is None else float(value)
        return figures

    def __getitem__(self, key: str) -> float:
        return self.as_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.as_dict())

    def __len__(self) -> int:
        return len(self.as_dict())

    def record(self, logger: Logger) -> None:
        """Log every figure under ``speq/phase_*``."""
        for key, value in self.as_dict().items():
            logger.record(f"speq/phase_{key}", value)

    def describe(self, number: int, num_timesteps: int, n_updates: int) -> str:
        """The phase's line (two with the convergence rule) for ``verbose >= 1``."""
        if self.q_bias_states > 0:
            bias = f"Q-bias {self.q_bias_before:.4g} -> {self.q_bias_after:.4g}"
        else:
            bias = "Q-bias n/a: no complete episode in the buffer outlasts the truncation margin"
        line = (
            f"SPEQ stabilization phase {number}: {self.updates} critic updates in {self.seconds:.1f} s "
            f"(timestep {num_timesteps}, critic loss {self.critic_loss_start:.4g} -> {self.critic_loss_end:.4g}, "
            f"{bias}{', compiled' if self.compiled else ''})"
        )
        c = self.convergence
        if c is None:
            return line
        # the first change needs a lag's worth of updates behind a check
        best = "none measured" if c.best_step is None else f"{c.best:.4g} at update {c.best_step}"
        ended = f"stopped early after {self.updates} of {n_updates}" if c.stopped_early else f"ran all {self.updates}"
        return f"{line}\n  critics' change: {c.first:.4g} -> smallest {best} -> {c.last:.4g}; {ended}"


def reference_update(model: PhaseModel, settings: PhaseSettings, check_finite: bool = True) -> th.Tensor:
    """
    One stabilization update written plainly with SB3's pieces: ``settings.updates`` is ``"critic"`` (the paper)
    or an ablation. Raises :class:`NonFiniteLoss` before stepping on a non-finite loss if ``check_finite``;
    returns the loss.
    """
    assert model.replay_buffer is not None
    replay_data = model.replay_buffer.sample(settings.batch_size, env=model._vec_normalize_env)
    loss = th.tensor(0.0 if settings.updates == "actor" else math.nan)
    if settings.updates in ("critic", "critic_actor"):
        loss = model._critic_loss(replay_data)
        critic = model.policy.critic
        targets = model.policy.critic_target.parameters() if settings.target_update else None  # type: ignore[attr-defined]
        critic_step(loss, critic.optimizer, critic.parameters(), targets, settings.tau, check_finite)
    if settings.updates in ("critic_actor", "actor"):
        model._actor_update(replay_data)
    return loss.detach()


class Phase:
    """
    One stabilization phase of ``model``: :meth:`run` makes up to N updates, fewer when the convergence rule ends
    it, on the model's fast update where it has one, and returns a :class:`PhaseStats`. It changes the networks and their
    modes only (back to eval mode when it ends, even when an update fails); ``applied`` counts the updates made,
    for the model's counters.

    :param model: the model whose networks the phase trains
    :param settings: the phase's settings, read from the model once
    :param number: the phase's number, for its progress bar
    :param progress_bar: show a progress bar over the updates
    """

    def __init__(self, model: PhaseModel, settings: PhaseSettings, number: int, progress_bar: bool = False):
        self.model = model
        self.settings = settings
        self.number = number
        self.progress_bar = progress_bar
        paths = model.phase_paths(settings)
        #: why the fast path cannot run this phase (``None``: it runs, or the reference path was asked for)
        self.fallback: str | None = paths["phase_fallback"]
        self.fast_path = paths["phase_path"] == "fast"
        self.compile: bool = paths["phase_compile"]
        #: updates applied so far, counted even when the phase stops on an error or Ctrl-C
        self.applied = 0
        self.losses = th.full((settings.n_updates,), math.nan, device=model.policy.device)

    def run(self) -> PhaseStats:
        """Run the phase and return what it did."""
        model, settings = self.model, self.settings
        bias_before = q_bias(model)
        start = time.perf_counter()
        fast: FastUpdate | None = None
        pbar = None
        try:  # whatever fails (a missing progress bar package, Ctrl-C, a bad loss), nothing stays attached
            with update_modes(model.policy, critic_only=settings.updates == "critic"):
                pbar = self._progress_bar()
                fast = model.fast_update(settings, self.compile) if self.fast_path else None
                check = self._convergence_check()
                done = self._updates(fast, check, pbar)
        finally:
            model.policy.critic.optimizer.zero_grad(set_to_none=True)
            if pbar is not None:
                pbar.close()
        compiled = fast is not None and fast.compiled  # compilation can fail and fall back
        convergence = check.finish() if check is not None else None
        return self._stats(done, time.perf_counter() - start, compiled, bias_before, convergence)

    def _convergence_check(self) -> ConvergenceCheck | None:
        """The convergence rule's check of this phase, its first values taken (``None``: no rule)."""
        rule, model = self.settings.early_stopping, self.model
        if rule is None:
            return None
        assert model.replay_buffer is not None
        return ConvergenceCheck(
            model.policy.critic, model.replay_buffer, model._vec_normalize_env, rule, self.settings.n_updates
        )

    def _progress_bar(self) -> Any:
        """A progress bar over the phase's updates, if asked for."""
        if not self.progress_bar:
            return None
        from tqdm.rich import tqdm

        return tqdm(total=self.settings.n_updates, desc=f"stabilization {self.number}", leave=False)

    def _stats(
        self, done: int, seconds: float, compiled: bool, bias_before: dict[str, float], convergence: ConvergenceStats | None
    ) -> PhaseStats:
        """What the phase did, its losses averaged over the first and the last windows of its updates."""
        bias_after = q_bias(self.model)
        window = max(min(LOSS_WINDOW, done // 2), 1)
        losses = self.losses[:done].cpu().numpy()
        return PhaseStats(
            updates=done,
            seconds=seconds,
            compiled=compiled,
            critic_loss_start=float(losses[:window].mean()),
            critic_loss_end=float(losses[-window:].mean()),
            q_bias_before=bias_before["bias"],
            q_bias_after=bias_after["bias"],
            normalized_q_bias_before=bias_before["normalized_bias"],
            normalized_q_bias_after=bias_after["normalized_bias"],
            mc_return=bias_after["mc_return"],
            q_bias_states=int(bias_after["n_states"]),
            convergence=convergence,
        )

    def _updates(self, fast: FastUpdate | None, check: ConvergenceCheck | None, pbar: Any) -> int:
        """The update loop: N updates, the convergence check every ``check_freq`` and at N; returns the updates made."""
        n = self.settings.n_updates
        # On CPU reading the loss costs nothing, so every update checks it before its optimizer step;
        # on GPU that would synchronise every update, so losses stay on the device, read once per block.
        check_finite = self.model.policy.device.type == "cpu"
        check_freq = check.settings.check_freq if check is not None else n
        if fast is not None:  # the update, chosen once
            update = functools.partial(fast.step, check_finite)
        else:
            update = functools.partial(reference_update, self.model, self.settings, check_finite)
        read = 0  # the updates whose losses were read
        for done in range(1, n + 1):
            try:
                self.losses[done - 1] = update()
            except NonFiniteLoss as error:  # on CPU: raised before the bad update's step
                raise NonFiniteLoss(f"{error} at update {done} of {n}") from None
            self.applied += 1
            checked = done % check_freq == 0 or done == n
            if checked or done - read == BLOCK:
                self._read_losses(read, done)
                if pbar is not None:
                    pbar.update(done - read)
                read = done
            if check is not None and checked and check.check(done):
                return done
        return n

    def _read_losses(self, start: int, end: int) -> None:
        """Raise on the first non-finite loss of updates ``start`` to ``end`` (on GPU the block up to it was applied)."""
        losses = self.losses[start:end].cpu().numpy()
        bad = np.flatnonzero(~np.isfinite(losses))
        if bad.size > 0:
            where = f"at update {start + int(bad[0]) + 1} of {self.settings.n_updates}"
            raise NonFiniteLoss(f"critic loss is {losses[bad[0]]} {where} (on GPU the block up to it was applied)")


@contextmanager
def update_modes(policy: Any, critic_only: bool) -> Iterator[None]:
    """
    The networks' modes of a phase: the critics in training mode (dropout on), the target's as configured, the
    actor frozen in eval mode for critic-only phases; eval mode again after, whatever happens.
    """
    try:
        policy.set_training_mode(True)
        if hasattr(policy, "critic_target"):  # CrossQ's policy has none
            policy.critic_target.set_training_mode(policy.target_dropout)
        if critic_only:
            policy.actor.set_training_mode(False)
        yield
    finally:
        policy.set_training_mode(False)
