"""
The fast path of a stabilization phase: the replay buffer frozen into one device tensor, the critic loss
as one pure function (:func:`phase_loss`) and its compilation (docs/performance.md).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.utils import obs_as_tensor

from sb3_speq.common.buffers import transitions
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.speq import losses
from sb3_speq.speq.losses import critic_step, squashed_sample, target_subset, td_target
from sb3_speq.speq.policies import DropoutEnsembleCritic, ensemble_forward

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ

#: states per forward pass when freezing the buffer
_CHUNK = 65_536
#: ``stabilization_compile="auto"`` compiles phases of at least this many updates (on CPU)
COMPILE_MIN_UPDATES = 10_000
Params = Sequence[th.Tensor]
#: the compiled :func:`phase_loss` per device type, made on first use and shared by every phase
_COMPILED: dict[str, Callable[..., th.Tensor]] = {}
_COMPILE_FAILED: list[str] = []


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
    activation = model.policy.critic.activation
    if type(activation) is not th.nn.ReLU:  # phase_loss's ensemble_forward applies its default, ReLU
        return f"activation_fn={type(activation).__name__} (the fast path is written for ReLU)"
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
        assert isinstance(buffer, ReplayBuffer | DictReplayBuffer)
        self.n_envs = buffer.n_envs
        self.upper_bound = buffer.buffer_size if buffer.full else buffer.pos
        self.table, self.widths = self._freeze(model, buffer)
        self.action_dim = self.widths[1]
        # masks are consumed by one update before the next is drawn, so their buffers can be reused
        self.sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.target_sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.loss_fn: Callable[..., th.Tensor] = (compiled_phase_loss(self.device) if compile else None) or phase_loss
        #: whether the loss runs compiled (False after a failed compilation)
        self.compiled = self.loss_fn is not phase_loss
        self._positions: dict[int, th.Tensor] = {}

    @th.no_grad()
    def _freeze(self, model: SPEQ, buffer: ReplayBuffer | DictReplayBuffer) -> tuple[th.Tensor, tuple[int, ...]]:
        pos = np.repeat(np.arange(self.upper_bound), self.n_envs)
        env = np.tile(np.arange(self.n_envs), self.upper_bound)
        columns = []
        for start in range(0, len(pos), _CHUNK):
            part = slice(start, start + _CHUNK)
            data = transitions(buffer, pos[part], env[part], model._vec_normalize_env)
            obs = obs_as_tensor(data["obs"], self.device)
            next_obs = obs_as_tensor(data["next_obs"], self.device)
            features = self.critic.extract_features(obs, self.critic.features_extractor)
            next_features = self.critic_target.extract_features(next_obs, self.critic_target.features_extractor)
            mean, log_std, _ = model.actor.get_action_dist_params(next_obs)
            log_density_const = -log_std.sum(dim=1, keepdim=True) - 0.5 * mean.shape[1] * math.log(2 * math.pi)
            discounts = model.gamma * (1.0 - data["dones"]).reshape(-1, 1)
            stored = [th.as_tensor(c, device=self.device).float() for c in (data["actions"], data["rewards"], discounts)]
            stored[0] = stored[0].reshape(len(discounts), -1)
            row = [features.float(), *stored, next_features.float(), mean, log_std.exp(), log_density_const]
            columns.append(th.cat(row, dim=1))
        action_dim = mean.shape[1]
        widths = (features.shape[1], action_dim, 1, 1, next_features.shape[1], action_dim, action_dim, 1)
        return th.cat(columns), widths

    def sample_indices(self, positions: np.ndarray | None = None) -> th.Tensor:
        """
        Row indices of one uniform mini-batch over the buffer (or its ``positions``): on CPU drawn as SB3's
        ``ReplayBuffer.sample`` draws them (the same batches for a seed), on GPU on the device.
        """
        high = self.upper_bound if positions is None else len(positions)
        if self.device.type == "cpu":
            batch_inds = np.random.randint(0, high, size=self.batch_size)
            if positions is not None:
                batch_inds = positions[batch_inds]
            if self.n_envs == 1:  # numpy draws nothing for a range of one value: same stream
                return th.from_numpy(batch_inds)
            env_inds = np.random.randint(0, high=self.n_envs, size=(self.batch_size,))
            return th.from_numpy(batch_inds * self.n_envs + env_inds)
        picks = th.randint(0, high, (self.batch_size,), device=self.device)
        if positions is not None:
            if id(positions) not in self._positions:  # one copy to the device per phase
                self._positions[id(positions)] = th.as_tensor(positions, device=self.device)
            picks = self._positions[id(positions)][picks]
        return picks * self.n_envs + th.randint(0, self.n_envs, (self.batch_size,), device=self.device)

    def update(self, indices: th.Tensor, check_finite: bool = True) -> th.Tensor:
        """One critic update on the frozen buffer's rows ``indices`` (:func:`~sb3_speq.speq.phase.reference_update`'s)."""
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
            self.loss_fn = phase_loss
            self.compiled = False
            loss = phase_loss(*args, self.widths, self.n_layers)
        critic_step(loss, self.optimizer, self.params, self.target_params, self.tau, check_finite)
        return loss.detach()
