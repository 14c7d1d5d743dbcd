"""One stabilization phase (Algorithm 1 with G = N) on SB3's sampler or a frozen buffer (docs/performance.md)."""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.utils import obs_as_tensor, polyak_update

from sb3_speq.common.buffers import transitions
from sb3_speq.common.diagnostics import q_bias
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.speq import losses
from sb3_speq.speq.early_stopping import PhaseValidation
from sb3_speq.speq.losses import NonFiniteLoss, NonFiniteLossError, squashed_sample, target_subset, td_target
from sb3_speq.speq.policies import DropoutEnsembleCritic, ensemble_forward

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ

#: states per forward pass when freezing the buffer
_CHUNK = 65_536
#: ``stabilization_compile="auto"`` compiles phases of at least this many updates (on CPU)
COMPILE_MIN_UPDATES = 10_000
#: updates per block: the phase reads its losses (and checks them on GPU) once per block
BLOCK = 500
Params = Sequence[th.Tensor]
#: the compiled :func:`phase_loss` per device type, made on first use and shared by every phase
_COMPILED: dict[str, Callable[..., th.Tensor]] = {}
_COMPILE_FAILED: list[str] = []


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
    loss = float("nan")
    if updates in ("critic", "critic_actor"):
        loss = model._critic_update(replay_data, check_finite)
        if check_finite and not np.isfinite(loss):
            raise NonFiniteLoss(loss)
        polyak_update(model.critic.parameters(), model.critic_target.parameters(), model.tau)
    if updates in ("critic_actor", "actor"):
        model._actor_update(replay_data)
        loss = 0.0 if updates == "actor" else loss
    return th.tensor(loss)


def fast_path_unsupported(model: SPEQ) -> str | None:
    """Why :class:`FastStabilization` cannot run this model's phase (``None``: it can)."""
    buffer = model.replay_buffer
    if type(buffer) not in (ReplayBuffer, DictReplayBuffer):
        return f"replay buffer class {type(buffer).__name__}"
    if buffer.optimize_memory_usage:  # type: ignore[union-attr]
        return "optimize_memory_usage=True"
    if model.use_sde:
        return "use_sde=True"
    for name, critic in (("critic", model.critic), ("critic_target", model.critic_target)):
        if any(True for _ in critic.features_extractor.parameters()):
            return f"a {name} features extractor with trainable parameters"
    if model.stabilization_updates != "critic":
        return f"stabilization_updates={model.stabilization_updates!r}"
    return None


def phase_loss(
    params: Sequence[th.Tensor],
    target_params: Sequence[th.Tensor],
    rows: th.Tensor,
    noise: th.Tensor,
    masks: Sequence[th.Tensor] | None,
    target_masks: Sequence[th.Tensor] | None,
    ent_coef: th.Tensor,
    subset: th.Tensor | None,
    widths: tuple[int, ...],
    n_layers: int,
) -> th.Tensor:
    """
    The critic loss of one phase update as a pure function (what ``torch.compile`` compiles) of both critics'
    parameters, ``(batch, width)`` rows of the frozen buffer (columns of ``widths``), ``(batch, A)`` noise for
    the next actions, the dropout masks (``None``: none), alpha (a tensor: no recompile) and RedQ's subset.
    """
    n_critics = params[0].shape[0]
    online_input = rows[:, : widths[0] + widths[1]].expand(n_critics, -1, -1)
    _, _, rewards, discounts, next_features, mean, std, log_density_const = rows.split(widths, dim=1)
    with th.no_grad():
        next_actions, next_log_prob = squashed_sample(mean, std, log_density_const, noise)
        target_input = th.cat([next_features, next_actions], dim=1).expand(n_critics, -1, -1)
        next_q = ensemble_forward(target_input, *_layers(target_params, n_layers), masks=target_masks)
        target_q = td_target(rewards, discounts, next_q, next_log_prob, ent_coef, subset)
    return losses.critic_loss(ensemble_forward(online_input, *_layers(params, n_layers), masks=masks), target_q)


def _layers(params: Params, n_layers: int) -> tuple[Params, Params, Params, Params]:
    """Weights, biases, LayerNorm weights and LayerNorm biases from the flat parameter list."""
    a, b = n_layers, 2 * n_layers
    c = b + (len(params) - b) // 2
    return params[:a], params[a:b], params[b:c], params[c:]


def compiled_phase_loss(device: th.device) -> Callable[..., th.Tensor] | None:
    """:func:`phase_loss` compiled for ``device`` (once per process), ``None`` if compiling failed before."""
    if not _COMPILE_FAILED and device.type not in _COMPILED:
        # CUDA graphs on GPU (LeanRL's route): the update's many small kernels launched as one graph
        mode = "reduce-overhead" if device.type == "cuda" else None
        _COMPILED[device.type] = th.compile(phase_loss, dynamic=False, mode=mode)
    return None if _COMPILE_FAILED else _COMPILED[device.type]


class FastStabilization:
    """
    The fast path for ``model``'s phase: the buffer frozen into one device tensor whose rows hold
    ``[phi(s), a, r, gamma (1 - d), phi(s'), mu(s'), sigma(s'), c(s')]`` (``phi`` the critic's
    parameter-free features, ``mu, sigma`` the frozen actor's Gaussian, ``c = -sum(log sigma) - A/2 log(2 pi)``:
    exact in distribution, since the actor cannot change during a phase), one gather per mini-batch,
    the loss :func:`phase_loss` compiled if ``compile`` (eager, with a warning, if that fails).
    """

    def __init__(self, model: SPEQ, compile: bool = False):
        reason = fast_path_unsupported(model)
        if reason is not None:
            raise ValueError(f"the fast stabilization path does not support {reason}")
        self.critic: DropoutEnsembleCritic = model.policy.critic
        self.critic_target: DropoutEnsembleCritic = model.policy.critic_target
        self.optimizer, self.device, self.batch_size = model.critic.optimizer, model.device, model.batch_size
        self.tau, self.n_target, self.ent_coef = model.tau, model.n_target_critics, model.current_ent_coef()
        self.params: list[th.Tensor] = list(self.critic.parameters())
        self.target_params: list[th.Tensor] = list(self.critic_target.parameters())
        self.n_layers = len(self.critic.weights)
        buffer = model.replay_buffer
        assert isinstance(buffer, ReplayBuffer | DictReplayBuffer)
        self.n_envs, self.upper_bound = buffer.n_envs, buffer.buffer_size if buffer.full else buffer.pos
        self.table, self.widths = self._freeze(model, buffer)
        self.action_dim = self.widths[1]
        # masks are consumed by one update before the next is drawn, so their buffers can be reused
        self.sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.target_sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.loss_fn: Callable[..., th.Tensor] = (compiled_phase_loss(self.device) if compile else None) or phase_loss
        #: whether the loss runs compiled (False after a failed compilation)
        self.compiled = self.loss_fn is not phase_loss
        self._positions: tuple[np.ndarray, th.Tensor] | None = None

    @th.no_grad()
    def _freeze(self, model: SPEQ, buffer: ReplayBuffer | DictReplayBuffer) -> tuple[th.Tensor, tuple[int, ...]]:
        n = self.upper_bound * self.n_envs
        pos, env = np.repeat(np.arange(self.upper_bound), self.n_envs), np.tile(np.arange(self.n_envs), self.upper_bound)
        columns = []
        for start in range(0, n, _CHUNK):
            data = transitions(buffer, pos[start : start + _CHUNK], env[start : start + _CHUNK], model._vec_normalize_env)
            obs, next_obs = obs_as_tensor(data["obs"], self.device), obs_as_tensor(data["next_obs"], self.device)
            features = self.critic.extract_features(obs, self.critic.features_extractor)
            next_features = self.critic_target.extract_features(next_obs, self.critic_target.features_extractor)
            mean, log_std, _ = model.actor.get_action_dist_params(next_obs)
            log_density_const = -log_std.sum(dim=1, keepdim=True) - 0.5 * mean.shape[1] * math.log(2 * math.pi)
            discounts = model.gamma * (1.0 - data["dones"])
            stored = [data["actions"].reshape(len(discounts), -1), data["rewards"], discounts.reshape(-1, 1)]
            columns.append(th.cat([features.float(), *(th.as_tensor(c, device=self.device).float() for c in stored),
                                   next_features.float(), mean, log_std.exp(), log_density_const], dim=1))  # fmt: skip
        action_dim = mean.shape[1]
        widths = (features.shape[1], action_dim, 1, 1, next_features.shape[1], action_dim, action_dim, 1)
        return th.cat(columns) if len(columns) > 1 else columns[0], widths

    def sample_indices(self, positions: np.ndarray | None = None) -> th.Tensor:
        """
        Row indices of one uniform mini-batch over the buffer (or its ``positions``): on CPU drawn as SB3's
        ``ReplayBuffer.sample`` draws them (the same batches for a seed), on GPU on the device.
        """
        if self.device.type == "cpu":
            batch_inds = np.random.randint(0, self.upper_bound if positions is None else len(positions), size=self.batch_size)
            if positions is not None:
                batch_inds = positions[batch_inds]
            if self.n_envs == 1:  # numpy draws nothing for a range of one value: same stream
                return th.from_numpy(batch_inds)
            return th.from_numpy(batch_inds * self.n_envs + np.random.randint(0, high=self.n_envs, size=(self.batch_size,)))
        if positions is None:
            return th.randint(0, self.upper_bound * self.n_envs, (self.batch_size,), device=self.device)
        if self._positions is None or self._positions[0] is not positions:
            self._positions = (positions, th.as_tensor(positions, device=self.device))
        picks = self._positions[1][th.randint(0, len(positions), (self.batch_size,), device=self.device)]
        return picks * self.n_envs + th.randint(0, self.n_envs, (self.batch_size,), device=self.device)

    def update(self, indices: th.Tensor, check_finite: bool = True) -> th.Tensor:
        """One critic update on the frozen buffer's rows ``indices`` (:func:`reference_update`'s); returns the loss."""
        rows = self.table.index_select(0, indices)
        noise = th.randn(self.batch_size, self.action_dim, device=self.device)
        subset = target_subset(self.critic.n_critics, self.n_target, self.device)
        masks = self.critic.dropout_masks(self.batch_size, sampler=self.sampler)
        target_masks = self.critic_target.dropout_masks(self.batch_size, sampler=self.target_sampler)
        args = (self.params, self.target_params, rows, noise, masks, target_masks, self.ent_coef, subset)
        try:
            loss = self.loss_fn(*args, self.widths, self.n_layers)
        except Exception as error:
            if not self.compiled:
                raise
            # compiling needs a working C++ toolchain; never fail a run over it
            _COMPILE_FAILED.append(repr(error))
            warnings.warn(f"SPEQ: torch.compile of the phase update failed ({error!r}); using the eager update")
            self.loss_fn, self.compiled = phase_loss, False
            loss = phase_loss(*args, self.widths, self.n_layers)
        if check_finite:  # one read of the scalar, cheaper than th.isfinite (a few small ops per update)
            value = loss.item()
            if not math.isfinite(value):
                raise NonFiniteLoss(value)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with th.no_grad():
            th._foreach_lerp_(self.target_params, self.params, self.tau)
        return loss.detach()


class Phase:
    """
    One stabilization phase of ``model``: ``run()`` makes up to ``n_updates`` (N) critic updates, fewer
    when early stopping ends it, on the fast path where it applies, and returns the statistics. The
    modes and gradients are left as after a phase even when an update fails.
    """

    def __init__(self, model: SPEQ, n_updates: int, progress_bar: bool = False):
        self.model, self.n_updates, self.progress_bar = model, n_updates, progress_bar
        self.number = model.n_stabilization_phases + 1
        reason = fast_path_unsupported(model) if model.stabilization_impl == "fast" else None
        if reason is not None and model.verbose >= 1 and not model._warned_fallback:
            print(f"SPEQ: stabilization uses the reference path ({reason})")
            model._warned_fallback = True
        self.fast_path = model.stabilization_impl == "fast" and reason is None
        self.compile = model.stabilization_compile is True or (
            model.stabilization_compile == "auto" and model.device.type == "cpu" and n_updates >= COMPILE_MIN_UPDATES
        )
        #: updates made so far
        self.done = 0

    def run(self) -> dict[str, float]:
        """Run the phase; return ``updates``, ``seconds``, the losses, the Q-bias and early stopping's figures."""
        model, bias_before, start, pbar = self.model, q_bias(self.model), time.perf_counter(), None
        fast: FastStabilization | None = None
        validation: PhaseValidation | None = None
        try:  # whatever fails (a missing progress bar package, Ctrl-C, a bad loss), the modes are reset below
            model.policy.set_training_mode(True)
            model.critic_target.set_training_mode(model.policy.target_dropout)
            if model.stabilization_updates == "critic":
                model.actor.set_training_mode(False)
            if self.progress_bar:
                from tqdm.rich import tqdm

                pbar = tqdm(total=self.n_updates, desc=f"stabilization {self.number}", leave=False)
            fast = FastStabilization(model, compile=self.compile) if self.fast_path else None
            if model.early_stopping is not None:
                validation = PhaseValidation(model, model.early_stopping, self.n_updates)
                validation.check(0)
            loss_start, loss_end = self._updates(fast, validation, pbar)
            if validation is not None:
                validation.finish(self.done)
        finally:
            compiled = fast is not None and fast.compiled  # compilation can fail and fall back
            if fast is not None:  # nothing left attached to the modules
                fast.optimizer.zero_grad(set_to_none=True)
            if pbar is not None:
                pbar.close()
            model.policy.set_training_mode(False)
        seconds = time.perf_counter() - start
        model.n_stabilization_phases = self.number
        bias_after = q_bias(model)
        stats = {"updates": float(self.done), "seconds": seconds, "critic_loss_start": loss_start,
                 "critic_loss_end": loss_end, "compiled": float(compiled), "q_bias_before": bias_before["bias"],
                 "q_bias_after": bias_after["bias"], "normalized_q_bias_before": bias_before["normalized_bias"],
                 "normalized_q_bias_after": bias_after["normalized_bias"], "mc_return": bias_after["mc_return"]}  # fmt: skip
        return {**stats, **(validation.summary() if validation is not None else {})}

    def _updates(self, fast: FastStabilization | None, validation: PhaseValidation | None, pbar: Any) -> tuple[float, float]:
        """The update loop, in blocks between two validation checks; returns the first and last block's mean loss."""
        model, n = self.model, self.n_updates
        # On CPU reading the loss costs nothing, so every update checks it before its optimizer step;
        # on GPU that would synchronise every update, so losses stay on the device, checked per block.
        check_finite = model.device.type == "cpu"
        positions = validation.train_positions if validation is not None else None  # held out of every batch
        check_freq = validation.settings.check_freq if validation is not None else n
        values = th.empty(BLOCK, device=model.device)
        first = last = math.nan
        next_check = min(check_freq, n)
        while self.done < n:
            block = min(BLOCK, n - self.done, next_check - self.done)
            for i in range(block):
                try:
                    if fast is not None:
                        values[i] = fast.update(fast.sample_indices(positions), check_finite)
                    else:
                        values[i] = reference_update(model, check_finite, model.stabilization_updates, positions)
                except NonFiniteLoss as error:  # on CPU: raised before the bad update's step
                    raise self._error(error.args[0], self.done + i) from None
                if model.stabilization_updates != "actor":  # counted as applied: an interrupted phase counts what it did
                    model.critic_updates_stabilization += 1
            block_losses = values[:block].cpu().numpy()
            bad = np.flatnonzero(~np.isfinite(block_losses))
            if bad.size > 0:  # on GPU: the block up to the bad update was applied
                raise self._error(block_losses[bad[0]], self.done + int(bad[0]), " (on GPU the block up to it was applied)")
            # windowed means: one batch's loss is too noisy to show the phase's curve
            first = float(block_losses.mean()) if self.done == 0 else first
            last = float(block_losses.mean())
            self.done += block
            if pbar is not None:
                pbar.update(block)
            if validation is not None and self.done == next_check:
                next_check = min(next_check + check_freq, n)
                if validation.check(self.done):
                    break
        return first, last

    def _error(self, value: float, done: int, note: str = "") -> NonFiniteLossError:
        return NonFiniteLossError(
            f"critic loss is {value} in stabilization phase {self.number} at update {done + 1} of {self.n_updates}; "
            f"training stopped{note}"
        )


def record_phase(model: SPEQ, stats: dict[str, float], n_updates: int) -> None:
    """Log what :meth:`Phase.run` returned under ``speq/phase_*`` with the counters; print it at ``verbose >= 1``."""
    done, seconds = int(stats["updates"]), stats["seconds"]
    model.logger.record("speq/phase_updates", done)
    model.logger.record("speq/phase_updates_per_second", done / seconds if seconds > 0 else 0.0)
    model.logger.record("speq/phase_compiled", int(stats["compiled"]))
    for key in (key for key in stats if key not in ("updates", "compiled", "val_checks")):
        model.logger.record(f"speq/phase_{key}", stats[key])
    model._record_counters()
    if model.verbose < 1:
        return
    print(
        f"SPEQ stabilization phase {model.n_stabilization_phases}: {done} critic updates in {seconds:.1f} s "
        f"(timestep {model.num_timesteps}, critic loss {stats['critic_loss_start']:.4g} -> {stats['critic_loss_end']:.4g}, "
        f"Q-bias {stats['q_bias_before']:.4g} -> {stats['q_bias_after']:.4g}" + (", compiled)" if stats["compiled"] else ")")
    )
    if "val_first" in stats:
        settings, best_step = model.early_stopping, stats["val_best_step"]  # nan: the phase ended within the warm-up
        restored = settings is not None and settings.restore_best and math.isfinite(best_step) and best_step != done
        print(
            f"  validation {settings.metric if settings else ''}: {stats['val_first']:.4g} -> best {stats['val_best']:.4g} "
            f"at update {best_step:.0f} -> {stats['val_last']:.4g}; "
            + (f"stopped early after {done} of {n_updates}" if stats["stopped_early"] else f"ran all {done}")
            + (", best critics restored" if restored else "")
        )
