"""One stabilization phase (Algorithm 1 with G = N): the update loop, the plain reference update and its result."""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_speq.common.diagnostics import q_bias
from sb3_speq.speq.early_stopping import PhaseCheck, ValidationStats, phase_check
from sb3_speq.speq.fast_phase import COMPILE_MIN_UPDATES, FastStabilization, fast_path_unsupported, wants_compile
from sb3_speq.speq.losses import NonFiniteLoss, critic_step

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ

#: updates per block: the phase reads its losses (and checks them on GPU) once per block
BLOCK = 500
#: ``critic_loss_start`` / ``critic_loss_end`` average this many updates (fewer in a phase of under 1,000)
LOSS_WINDOW = 500


@dataclass(frozen=True)
class PhaseStats(Mapping[str, float]):
    """
    What one stabilization phase did: returned by :meth:`SPEQ.stabilize`, given to
    :meth:`StabilizationCallback.on_phase_end` and logged as ``speq/phase_<name>``. A read-only mapping of those
    names to the figures (``stats["q_bias_before"]``, ``dict(stats)``, ``stats.get("val_best")``), and the same
    figures as attributes.

    :param updates: updates made (N, or fewer when early stopping ended the phase)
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
    :param validation: early stopping's figures (``None`` without early stopping)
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
    validation: ValidationStats | None = None

    @classmethod
    def empty(cls) -> PhaseStats:
        """What ``stabilize(0)`` returns: no update, every figure NaN."""
        nan = math.nan
        return cls(0, 0.0, False, nan, nan, nan, nan, nan, nan, nan, 0)

    def as_dict(self) -> dict[str, float]:
        """The figures by logged name (``speq/phase_<name>``), early stopping's as ``val_*`` and ``stopped_early``."""
        figures = {key: float(value) for key, value in asdict(self).items() if key != "validation"}
        figures["updates_per_second"] = self.updates / self.seconds if self.seconds > 0 else 0.0
        if self.validation is not None:
            v = self.validation
            figures.update(
                val_first=v.first,
                val_best=v.best,
                val_last=v.last,
                val_best_step=math.nan if v.best_step is None else float(v.best_step),
                val_checks=float(v.checks),
                stopped_early=float(v.stopped_early),
                val_restored=float(v.restored),
                val_seconds=v.seconds,
            )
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
        """The phase's line (two with early stopping) for ``verbose >= 1``."""
        if self.q_bias_states > 0:
            bias = f"Q-bias {self.q_bias_before:.4g} -> {self.q_bias_after:.4g}"
        else:
            bias = "Q-bias n/a: no complete episode in the buffer outlasts the truncation margin"
        line = (
            f"SPEQ stabilization phase {number}: {self.updates} critic updates in {self.seconds:.1f} s "
            f"(timestep {num_timesteps}, critic loss {self.critic_loss_start:.4g} -> {self.critic_loss_end:.4g}, "
            f"{bias}{', compiled' if self.compiled else ''})"
        )
        v = self.validation
        if v is None:
            return line
        if v.best_step is not None:
            best = f"{v.best:.4g} at update {v.best_step}"
        elif v.metric == "converged":  # the first change needs a lag's worth of updates behind a check
            best = "none measured: no check had the lag's updates behind it"
        else:
            best = "none after the warm-up"
        ended = f"stopped early after {self.updates} of {n_updates}" if v.stopped_early else f"ran all {self.updates}"
        restored = ", best critics restored" if v.restored else ""
        return f"{line}\n  validation {v.metric}: {v.first:.4g} -> best {best} -> {v.last:.4g}; {ended}{restored}"


def reference_update(
    model: SPEQ, check_finite: bool = True, updates: str = "critic", positions: np.ndarray | None = None
) -> th.Tensor:
    """
    One stabilization update written plainly with SB3's pieces: ``updates`` is ``"critic"`` (the
    paper) or an ablation, ``positions`` the buffer positions to draw from (``None``: all). Raises
    :class:`NonFiniteLoss` before stepping on a non-finite loss if ``check_finite``; returns the loss.
    """
    buffer = model.replay_buffer
    assert buffer is not None
    if positions is None:
        replay_data = buffer.sample(model.batch_size, env=model._vec_normalize_env)
    else:
        batch_inds = positions[np.random.randint(0, len(positions), size=model.batch_size)]
        replay_data = buffer._get_samples(batch_inds, env=model._vec_normalize_env)
    loss = th.tensor(0.0 if updates == "actor" else math.nan)
    if updates in ("critic", "critic_actor"):
        loss = model._critic_loss(replay_data)
        critic = model.critic
        critic_step(loss, critic.optimizer, critic.parameters(), model.critic_target.parameters(), model.tau, check_finite)
    if updates in ("critic_actor", "actor"):
        model._actor_update(replay_data)
    return loss.detach()


class Phase:
    """
    One stabilization phase of ``model``: :meth:`run` makes up to ``n_updates`` (N) updates, fewer when early
    stopping ends it, on the fast path where it applies, and returns a :class:`PhaseStats`. It changes the
    networks and their modes only (back to eval mode when it ends, even when an update fails); ``applied``
    counts the updates made, for the model's counters.

    :param model: the SPEQ model (its settings are read once, here)
    :param n_updates: the paper's N
    :param number: the phase's number, for its progress bar
    :param progress_bar: show a progress bar over the updates
    """

    def __init__(self, model: SPEQ, n_updates: int, number: int, progress_bar: bool = False):
        self.model = model
        self.n_updates = n_updates
        self.number = number
        self.progress_bar = progress_bar
        self.stabilization_updates = model.stabilization_updates
        self.early_stopping = model.early_stopping
        self.device = model.device
        #: why the fast path cannot run this phase (``None``: it runs, or the reference path was asked for)
        self.fallback = fast_path_unsupported(model) if model.stabilization_impl == "fast" else None
        self.fast_path = model.stabilization_impl == "fast" and self.fallback is None
        self.compile = wants_compile(model.stabilization_compile, self.device, n_updates, COMPILE_MIN_UPDATES)
        #: updates applied so far, counted even when the phase stops on an error or Ctrl-C
        self.applied = 0
        self.losses = th.full((n_updates,), math.nan, device=self.device)

    def run(self) -> PhaseStats:
        """Run the phase and return what it did."""
        model = self.model
        bias_before = q_bias(model)
        start = time.perf_counter()
        fast: FastStabilization | None = None
        pbar = None
        try:  # whatever fails (a missing progress bar package, Ctrl-C, a bad loss), nothing stays attached
            with update_modes(model, critic_only=self.stabilization_updates == "critic"):
                pbar = self._progress_bar()
                fast = FastStabilization(model, compile=self.compile) if self.fast_path else None
                check = phase_check(model, self.early_stopping, self.n_updates) if self.early_stopping else None
                if check is not None:
                    check.check(0)
                done = self._updates(fast, check, pbar)
                validation = check.finish(done) if check is not None else None
        finally:
            if fast is not None:
                fast.optimizer.zero_grad(set_to_none=True)
            if pbar is not None:
                pbar.close()
        compiled = fast is not None and fast.compiled  # compilation can fail and fall back
        return self._stats(done, time.perf_counter() - start, compiled, bias_before, validation)

    def _progress_bar(self) -> Any:
        """A progress bar over the phase's updates, if asked for."""
        if not self.progress_bar:
            return None
        from tqdm.rich import tqdm

        return tqdm(total=self.n_updates, desc=f"stabilization {self.number}", leave=False)

    def _stats(
        self, done: int, seconds: float, compiled: bool, bias_before: dict[str, float], validation: ValidationStats | None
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
            validation=validation,
        )

    def _updates(self, fast: FastStabilization | None, check: PhaseCheck | None, pbar: Any) -> int:
        """The update loop: N updates, a stop rule's check every ``check_freq`` and at N; returns the updates made."""
        n = self.n_updates
        # On CPU reading the loss costs nothing, so every update checks it before its optimizer step;
        # on GPU that would synchronise every update, so losses stay on the device, read once per block.
        check_finite = self.device.type == "cpu"
        positions = check.train_positions if check is not None else None  # held out of every batch
        check_freq = check.settings.check_freq if check is not None else n
        if fast is not None:  # the update, chosen once
            update = functools.partial(fast.step, check_finite, positions)
        else:
            update = functools.partial(reference_update, self.model, check_finite, self.stabilization_updates, positions)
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
            where = f"at update {start + int(bad[0]) + 1} of {self.n_updates}"
            raise NonFiniteLoss(f"critic loss is {losses[bad[0]]} {where} (on GPU the block up to it was applied)")


@contextmanager
def update_modes(model: SPEQ, critic_only: bool) -> Iterator[None]:
    """
    The networks' modes of a phase: the critics in training mode (dropout on), the target's as configured, the
    actor frozen in eval mode for critic-only phases; eval mode again after, whatever happens.
    """
    try:
        model.policy.set_training_mode(True)
        model.critic_target.set_training_mode(model.policy.target_dropout)
        if critic_only:
            model.actor.set_training_mode(False)
        yield
    finally:
        model.policy.set_training_mode(False)
