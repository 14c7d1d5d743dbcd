"""
What one stabilization phase does (paper, Algorithm 1 with G = N; authors' ``finetune_offline``).

For ``N`` updates, on the replay buffer as it stands: sample a mini-batch uniformly from the whole
buffer, draw ``a' ~ pi(.|s')`` from the frozen current policy, regress every critic on
``r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s'))`` with half the squared error
summed over critics, take one step of the critics' (shared) optimizer, Polyak-update the targets.
The actor and the entropy coefficient are not touched.

Two implementations compute this, from the same forward pass
(:func:`~sb3_speq.speq.policies.ensemble_forward`) and the same loss
(:func:`~sb3_speq.speq.losses.critic_loss`), with gradients from autograd:

- :func:`reference_update`, the update written plainly with SB3's pieces (``replay_buffer.sample``, the
  model's online SAC critic update, ``polyak_update``). It works for every buffer, policy and feature
  extractor SB3 supports and is the yardstick the fast path is tested against.
- :class:`FastStabilization`, the same computation arranged for speed: the buffer frozen once per phase
  into one tensor on the device (one gather per mini-batch), the frozen actor's Gaussian for every
  next state computed once per phase with fresh noise drawn every update (the policy cannot change
  during a phase, so this is exact in distribution), the critics run as one batched network,
  dropout masks drawn outside the loss by the geometric sampler, and the loss, :func:`phase_loss`,
  a pure function that runs eager for short phases and compiled with ``torch.compile`` for long
  ones (CUDA graphs on GPU); the optimizer's own ``step()`` and ``_foreach_lerp_`` for the targets.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.utils import polyak_update

from sb3_speq.common.diagnostics import q_bias
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.speq import losses
from sb3_speq.speq.early_stopping import PhaseValidation
from sb3_speq.speq.losses import NonFiniteLoss, NonFiniteLossError, squashed_sample, target_subset, td_target
from sb3_speq.speq.policies import DropoutEnsembleCritic, ensemble_forward

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ

#: states per forward pass when precomputing features and the actor's distribution
_CHUNK = 65_536
#: ``stabilization_compile="auto"`` compiles phases of at least this many updates (on CPU)
COMPILE_MIN_UPDATES = 10_000
#: updates per block: the phase reads its losses (and checks them on GPU) once per block
BLOCK = 500


def reference_update(
    model: SPEQ, check_finite: bool = True, updates: str = "critic", positions: np.ndarray | None = None
) -> th.Tensor:
    """
    One stabilization update written plainly: SB3's ``replay_buffer.sample``, the model's online
    SAC critic update, ``polyak_update``.

    :param model: the SPEQ model whose critics are updated
    :param check_finite: raise :class:`NonFiniteLoss` instead of stepping on a non-finite loss
    :param updates: ``"critic"`` (the paper); the ablations ``"critic_actor"`` and ``"actor"``
        also (or only) update the policy and the entropy coefficient
    :param positions: buffer positions to draw the batch from (``None``: the whole buffer, as
        ``replay_buffer.sample``; early stopping passes the complement of its validation set)
    :return: the critic loss (detached; 0 for ``"actor"``, which does not update the critics)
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
        model._actor_update(replay_data, [], [])
        if updates == "actor":
            loss = 0.0
    return th.tensor(loss)


def fast_path_unsupported(model: SPEQ) -> str | None:
    """
    Why the fast path cannot run this model's phase, or ``None`` when it can.

    :param model: the SPEQ model
    :return: a reason, for the log message that announces the fallback to :func:`reference_update`
    """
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
    return None


#: the compiled :func:`phase_loss` per device type, made on first use and shared by every phase
_COMPILED: dict[str, Callable[..., th.Tensor]] = {}
_COMPILE_FAILED: list[str] = []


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
    The critic loss of one phase update, a pure function of the parameters and the batch (what
    ``torch.compile`` compiles; autograd gives its gradient).

    :param params: the online critics' parameters in the module's order (weights, biases,
        LayerNorm weights, LayerNorm biases; each ``(n_critics, ...)``)
    :param target_params: the target critics' parameters, same order
    :param rows: ``(batch, width)`` rows of the frozen buffer (layout in :class:`FastStabilization`)
    :param noise: ``(batch, A)`` standard normal noise for the next actions
    :param masks: the online critics' dropout masks per hidden layer (``None``: no dropout)
    :param target_masks: the target critics' dropout masks (``None``: no dropout in the target)
    :param ent_coef: alpha (a tensor, so a new value does not recompile)
    :param subset: target critics the minimum is taken over (``None``: all)
    :param widths: the column widths of ``rows``
    :param n_layers: linear layers per critic
    :return: the loss (0-dim)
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


def _layers(
    params: Sequence[th.Tensor], n_layers: int
) -> tuple[Sequence[th.Tensor], Sequence[th.Tensor], Sequence[th.Tensor], Sequence[th.Tensor]]:
    n_ln = (len(params) - 2 * n_layers) // 2
    return (
        params[:n_layers],
        params[n_layers : 2 * n_layers],
        params[2 * n_layers : 2 * n_layers + n_ln],
        params[2 * n_layers + n_ln :],
    )


def compiled_phase_loss(device: th.device) -> Callable[..., th.Tensor] | None:
    """:func:`phase_loss` compiled for ``device`` (once per process), ``None`` if compiling failed before."""
    if _COMPILE_FAILED:
        return None
    if device.type not in _COMPILED:
        # CUDA graphs on GPU (LeanRL's route): the update's many small kernels launched as one graph
        mode = "reduce-overhead" if device.type == "cuda" else None
        _COMPILED[device.type] = th.compile(phase_loss, dynamic=False, mode=mode)
    return _COMPILED[device.type]


class FastStabilization:
    """
    The stabilization phase's fast path: the replay buffer frozen into one device tensor.

    Each row holds ``[phi(s), a, r, gamma (1 - d), phi(s'), mu(s'), sigma(s'), c(s')]`` where ``phi``
    is the critic's (parameter-free) feature extractor, ``mu, sigma`` the frozen actor's Gaussian at
    ``s'`` and ``c = -sum(log sigma) - A/2 log(2 pi)`` the constant part of its log-density.

    :param model: the SPEQ model; its replay buffer, actor and entropy coefficient are read once
    :param compile: compute the loss with :func:`phase_loss` compiled by ``torch.compile`` (falls back
        to eager, with a warning, when compilation fails, e.g. without a C++ compiler)
    """

    def __init__(self, model: SPEQ, compile: bool = False):
        reason = fast_path_unsupported(model)
        if reason is not None:
            raise ValueError(f"the fast stabilization path does not support {reason}")
        self.critic: DropoutEnsembleCritic = model.policy.critic
        self.critic_target: DropoutEnsembleCritic = model.policy.critic_target
        self.optimizer = model.critic.optimizer
        self.device = model.device
        self.batch_size = model.batch_size
        self.tau = model.tau
        self.n_target = model.n_target_critics
        self.ent_coef = model.current_ent_coef()
        self.params: list[th.Tensor] = list(self.critic.parameters())
        self.target_params: list[th.Tensor] = list(self.critic_target.parameters())
        self.n_layers = len(self.critic.weights)
        buffer = model.replay_buffer
        assert buffer is not None
        self.n_envs = buffer.n_envs
        self.upper_bound = buffer.buffer_size if buffer.full else buffer.pos
        self.table, self.widths = self._freeze(model)
        self.action_dim = self.widths[1]
        # masks are consumed by one update before the next is drawn, so their buffers can be reused
        self.sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.target_sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.loss_fn: Callable[..., th.Tensor] = phase_loss
        if compile:
            self.loss_fn = compiled_phase_loss(self.device) or phase_loss
        #: whether the loss runs compiled (False after a failed compilation)
        self.compiled = self.loss_fn is not phase_loss
        self._positions: tuple[np.ndarray, th.Tensor] | None = None

    def close(self) -> None:
        """End of the phase: nothing is left attached to the modules (call once, also after an error)."""
        self.optimizer.zero_grad(set_to_none=True)

    @th.no_grad()
    def _freeze(self, model: SPEQ) -> tuple[th.Tensor, tuple[int, ...]]:
        buffer = model.replay_buffer
        assert isinstance(buffer, ReplayBuffer | DictReplayBuffer)
        length, vec_normalize = self.upper_bound, model._vec_normalize_env
        n = length * self.n_envs

        def flat(array: np.ndarray) -> np.ndarray:
            return array[:length].reshape(n, *array.shape[2:])

        if isinstance(buffer, DictReplayBuffer):
            obs_np: np.ndarray | dict[str, np.ndarray] = {k: flat(v) for k, v in buffer.observations.items()}
            next_np: np.ndarray | dict[str, np.ndarray] = {k: flat(v) for k, v in buffer.next_observations.items()}
        else:
            obs_np, next_np = flat(buffer.observations), flat(buffer.next_observations)
        rewards = flat(buffer.rewards).reshape(n, 1)
        if vec_normalize is not None:
            obs_np = vec_normalize.normalize_obs(obs_np)
            next_np = vec_normalize.normalize_obs(next_np)
            rewards = vec_normalize.normalize_reward(rewards)
        dones = flat(buffer.dones) * (1.0 - flat(buffer.timeouts))

        def as_tensor(array: np.ndarray | dict[str, np.ndarray], start: int, stop: int) -> th.Tensor | dict[str, th.Tensor]:
            if isinstance(array, dict):
                return {k: th.as_tensor(v[start:stop], device=self.device) for k, v in array.items()}
            return th.as_tensor(array[start:stop], device=self.device)

        columns = []
        for start in range(0, n, _CHUNK):
            stop = min(start + _CHUNK, n)
            obs, next_obs = as_tensor(obs_np, start, stop), as_tensor(next_np, start, stop)
            features = self.critic.extract_features(obs, self.critic.features_extractor)
            next_features = self.critic_target.extract_features(next_obs, self.critic_target.features_extractor)
            mean, log_std, _ = model.actor.get_action_dist_params(next_obs)
            log_density_const = -log_std.sum(dim=1, keepdim=True) - 0.5 * mean.shape[1] * math.log(2 * math.pi)
            columns.append(
                th.cat(
                    [
                        features.float(),
                        th.as_tensor(buffer.actions[:length].reshape(n, -1)[start:stop], device=self.device).float(),
                        th.as_tensor(rewards[start:stop], device=self.device).float(),
                        th.as_tensor(model.gamma * (1.0 - dones[start:stop]), device=self.device).float().reshape(-1, 1),
                        next_features.float(),
                        mean,
                        log_std.exp(),
                        log_density_const,
                    ],
                    dim=1,
                )
            )
        action_dim = mean.shape[1]
        widths = (features.shape[1], action_dim, 1, 1, next_features.shape[1], action_dim, action_dim, 1)
        return th.cat(columns) if len(columns) > 1 else columns[0], widths

    def sample_indices(self, positions: np.ndarray | None = None) -> th.Tensor:
        """
        Row indices of one uniform mini-batch, over the whole buffer or over the buffer
        ``positions`` given (every env's transition at each).

        On CPU they are drawn from numpy's global generator exactly as SB3's ``ReplayBuffer.sample``
        draws them (transition, then env), so the fast and the reference path see the same batches
        for the same seed; on GPU they are drawn on the device to keep the loop free of copies.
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
        """
        One critic update on the rows ``indices``; same computation as :func:`reference_update`.

        :param indices: ``(batch,)`` row indices into the frozen buffer
        :param check_finite: raise :class:`NonFiniteLoss` instead of stepping on a non-finite loss
            (synchronises with the device, so the phase turns it off on GPU)
        :return: the critic loss (detached, on the device)
        """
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
    One stabilization phase of ``model``: ``run()`` makes up to ``n_updates`` critic updates
    (fewer when early stopping ends it) and returns the phase's statistics.

    The phase chooses its path (:class:`FastStabilization`, or :func:`reference_update` where the
    fast one does not apply), sets the training modes (actor frozen, dropout on), holds out the
    validation set of early stopping, checks every loss, and leaves the modes and gradients as after
    a phase even when an update fails.

    :param model: the SPEQ model
    :param n_updates: the most updates to make (the paper's N)
    :param progress_bar: show a progress bar over the updates
    """

    def __init__(self, model: SPEQ, n_updates: int, progress_bar: bool = False):
        self.model, self.n_updates, self.progress_bar = model, n_updates, progress_bar
        self.number = model.n_stabilization_phases + 1
        reason = fast_path_unsupported(model) if model.stabilization_impl == "fast" else None
        if model.stabilization_impl == "fast" and model.stabilization_updates != "critic":
            reason = f"stabilization_updates={model.stabilization_updates!r}"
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
        model = self.model
        bias_before = q_bias(model)
        start = time.perf_counter()
        fast: FastStabilization | None = None
        validation: PhaseValidation | None = None
        pbar = None
        try:
            # everything the phase sets up is inside the try: after a failure anywhere (a missing
            # progress bar package, Ctrl-C, a bad loss) the modes and gradients are reset as after a phase
            model.policy.set_training_mode(True)
            model.critic_target.set_training_mode(model.policy.target_dropout)
            if model.stabilization_updates == "critic":
                model.actor.set_training_mode(False)
            if self.progress_bar:
                from tqdm.rich import tqdm

                pbar = tqdm(total=self.n_updates, desc=f"stabilization {self.number}", leave=False)
            if self.fast_path:
                fast = FastStabilization(model, compile=self.compile)
            if model.early_stopping is not None:
                validation = PhaseValidation(model, model.early_stopping, self.n_updates)
                validation.check(0)
            loss_start, loss_end = self._updates(fast, validation, pbar)
            if validation is not None:
                validation.finish(self.done)
        finally:
            compiled = fast is not None and fast.compiled  # compilation can fail and fall back
            if fast is not None:
                fast.close()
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
        if validation is not None:
            stats.update(validation.summary())
        return stats

    def _updates(self, fast: FastStabilization | None, validation: PhaseValidation | None, pbar: Any) -> tuple[float, float]:
        """The update loop, in blocks between two validation checks; returns the first and last block's mean loss."""
        model, n = self.model, self.n_updates
        # On CPU reading the loss costs nothing, so every update checks it before its optimizer step;
        # on GPU that would synchronise every update, so losses stay on the device, checked per block.
        check_finite = model.device.type == "cpu"
        counts_critic = model.stabilization_updates != "actor"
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
                    raise NonFiniteLossError(
                        f"critic loss is {error.value} in stabilization phase {self.number} at update {self.done + i + 1} "
                        f"of {n}; training stopped"
                    ) from None
                if counts_critic:  # counted as each update is applied, so an interrupted phase counts what it did
                    model.critic_updates_stabilization += 1
            block_losses = values[:block].cpu().numpy()
            bad = np.flatnonzero(~np.isfinite(block_losses))
            if bad.size > 0:  # on GPU: the block up to the bad update was applied
                raise NonFiniteLossError(
                    f"critic loss is {block_losses[bad[0]]} in stabilization phase {self.number} at update "
                    f"{self.done + int(bad[0]) + 1} of {n}; training stopped (on GPU the block up to it was applied)"
                )
            # windowed means: one batch's loss is too noisy to show the phase's curve
            if self.done == 0:
                first = float(block_losses.mean())
            last = float(block_losses.mean())
            self.done += block
            if pbar is not None:
                pbar.update(block)
            if validation is not None and self.done == next_check:
                next_check = min(next_check + check_freq, n)
                if validation.check(self.done):
                    break
        return first, last


def record_phase(model: SPEQ, stats: dict[str, float], n_updates: int) -> None:
    """
    Log a phase's statistics under ``speq/phase_*`` and the counters, and print its line at ``verbose >= 1``.

    :param model: the SPEQ model the phase ran on
    :param stats: what :meth:`Phase.run` returned
    :param n_updates: the most updates the phase could make
    """
    done, seconds = int(stats["updates"]), stats["seconds"]
    model.logger.record("speq/phase_updates", done)
    model.logger.record("speq/phase_seconds", seconds)
    model.logger.record("speq/phase_updates_per_second", done / seconds if seconds > 0 else 0.0)
    model.logger.record("speq/phase_compiled", int(stats["compiled"]))
    keys = ["critic_loss_start", "critic_loss_end", "q_bias_before", "q_bias_after", "normalized_q_bias_before",
            "normalized_q_bias_after", "mc_return"]  # fmt: skip
    if "val_first" in stats:
        keys += ["val_first", "val_best", "val_last", "val_best_step", "stopped_early", "val_seconds"]
    for key in keys:
        model.logger.record(f"speq/phase_{key}", stats[key])
    model._record_counters()
    if model.verbose < 1:
        return
    print(
        f"SPEQ stabilization phase {model.n_stabilization_phases}: {done} critic updates in {seconds:.1f} s "
        f"(timestep {model.num_timesteps}, critic loss {stats['critic_loss_start']:.4g} -> {stats['critic_loss_end']:.4g}, "
        f"Q-bias {stats['q_bias_before']:.4g} -> {stats['q_bias_after']:.4g}" + (", compiled)" if stats["compiled"] else ")"),
        file=sys.stdout,
    )
    if "val_first" in stats:
        settings, best_step = model.early_stopping, stats["val_best_step"]  # nan: the phase ended within the warm-up
        restored = settings is not None and settings.restore_best and math.isfinite(best_step) and best_step != done
        print(
            f"  validation {settings.metric if settings else ''}: {stats['val_first']:.4g} -> best {stats['val_best']:.4g} "
            f"at update {best_step:.0f} -> {stats['val_last']:.4g}; "
            + (f"stopped early after {done} of {n_updates}" if stats["stopped_early"] else f"ran all {done}")
            + (", best critics restored" if restored else ""),
            file=sys.stdout,
        )
