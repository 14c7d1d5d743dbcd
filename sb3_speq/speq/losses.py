"""
SAC's critic loss, in its pieces and as one pure function of rows (:func:`phase_loss`) with its compilation, and
SPEQ's fast phase update on it, the replay buffer frozen into one device tensor (docs/performance.md): the online
update, the reference phase and the fast phase all take the loss from here.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecNormalize

from sb3_speq.common.buffers import transitions
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.common.phase import PhaseModel, PhaseSettings, critic_step
from sb3_speq.speq.policies import DropoutEnsembleCritic, SPEQPolicy, ensemble_forward

#: SB3's ``SquashedDiagGaussianDistribution`` epsilon in the tanh log-det correction
TANH_EPS = 1e-6
#: ``stabilization_compile="auto"`` compiles phases of at least this many updates (on CPU)
COMPILE_MIN_UPDATES = 10_000
#: ``online_compile="auto"`` compiles the online critic loss from this many critic updates per rollout (on CPU):
#: any UTD above SPEQ's 1, whose eager online update (and its random streams) stays SB3's
ONLINE_COMPILE_MIN_UPDATES = 2
#: states per forward pass when freezing the buffer
_CHUNK = 65_536
Params = Sequence[th.Tensor]
#: the compiled :func:`phase_loss` per device type, made on first use and shared by every phase
_COMPILED: dict[str, Callable[..., th.Tensor]] = {}
_COMPILE_FAILED: list[str] = []


def target_subset(n_critics: int, n_target: int | None, device: th.device) -> th.Tensor | None:
    """RedQ's in-target minimisation: a random ``n_target`` of the target critics (``None``: all)."""
    if n_target is None or n_target >= n_critics:
        return None
    return th.randperm(n_critics, device=device)[:n_target]


def critic_loss(current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
    """
    Half the mean squared TD error of ``(n_critics, batch, 1)`` Q-values against ``(batch, 1)`` targets,
    summed over critics (SB3 SAC's and the authors' loss); every path looks it up here when it runs.
    """
    return 0.5 * (current_q - target_q).pow(2).mean(dim=(1, 2)).sum()


def squashed_sample(
    mean: th.Tensor, std: th.Tensor, log_density_const: th.Tensor, noise: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """``tanh(mean + std * noise)`` and its log-density, as SB3 computes them; ``log_density_const``: see transition_rows."""
    actions = th.tanh(mean + std * noise)
    log_prob = (
        log_density_const
        - 0.5 * noise.pow(2).sum(dim=1, keepdim=True)
        - th.log(1 - actions.pow(2) + TANH_EPS).sum(dim=1, keepdim=True)
    )
    return actions, log_prob


def td_target(
    rewards: th.Tensor,
    discounts: th.Tensor,
    next_q: th.Tensor,
    next_log_prob: th.Tensor,
    ent_coef: th.Tensor,
    subset: th.Tensor | None,
) -> th.Tensor:
    """
    The soft TD target ``r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``, ``(batch, 1)``, from
    ``(n_critics, batch, 1)`` target Q-values; ``subset``: the critics to take the minimum over (``None``: all).
    """
    if subset is not None:
        next_q = next_q.index_select(0, subset)
    return rewards + discounts * (next_q.min(dim=0).values - ent_coef * next_log_prob)


def wants_compile(setting: bool | str, device: th.device, updates: int, threshold: int) -> bool:
    """
    The one compile rule of the phase and the online loss: ``True`` / ``False`` as set; ``"auto"``: on CPU when
    at least ``threshold`` updates run through the loss at a time (a phase's N, a rollout's online updates).
    """
    if setting == "auto":
        return device.type == "cpu" and updates >= threshold
    return bool(setting)


def row_loss_unsupported(policy: SPEQPolicy, use_sde: bool) -> str | None:
    """Why :func:`phase_loss` cannot compute ``policy``'s critic loss (``None``: it can), in a phase or online."""
    if use_sde:
        return "use_sde=True"
    for name, critic in (("critic", policy.critic), ("critic_target", policy.critic_target)):
        if any(True for _ in critic.features_extractor.parameters()):
            return f"a {name} features extractor with trainable parameters"
    activation = policy.critic.activation
    if type(activation) is not th.nn.ReLU:  # phase_loss's ensemble_forward applies its default, ReLU
        return f"activation_fn={type(activation).__name__} (the fast path is written for ReLU)"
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
    return critic_loss(ensemble_forward(online_input, *_layers(params, n_layers), masks=masks), target_q)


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


@th.no_grad()
def transition_rows(
    policy: SPEQPolicy,
    obs: th.Tensor | dict[str, th.Tensor],
    next_obs: th.Tensor | dict[str, th.Tensor],
    actions: th.Tensor,
    rewards: th.Tensor,
    discounts: th.Tensor,
) -> tuple[th.Tensor, tuple[int, ...]]:
    """
    The rows :func:`phase_loss` reads, ``[phi(s), a, r, gamma (1 - d), phi(s'), mu(s'), sigma(s'), c(s')]``, of
    transitions on the policy's device (``phi`` the critic's parameter-free features, ``mu, sigma`` the actor's
    Gaussian as it is now, ``c = -sum(log sigma) - A/2 log(2 pi)``), and the widths of those columns.
    """
    critic, critic_target = policy.critic, policy.critic_target
    features = critic.extract_features(obs, critic.features_extractor)
    next_features = critic_target.extract_features(next_obs, critic_target.features_extractor)
    mean, log_std, _ = policy.actor.get_action_dist_params(next_obs)
    log_density_const = -log_std.sum(dim=1, keepdim=True) - 0.5 * mean.shape[1] * math.log(2 * math.pi)
    n = len(discounts)
    stored = [actions.reshape(n, -1), rewards.reshape(n, 1), discounts.reshape(n, 1)]
    row = [features, *stored, next_features, mean, log_std.exp(), log_density_const]
    return th.cat([part.float() for part in row], dim=1), tuple(part.shape[1] for part in row)


class RowCriticLoss:
    """
    :func:`phase_loss` for ``policy``'s critics on rows of :func:`transition_rows`, with its own noise and dropout
    masks, compiled if ``compile`` (eager, with a warning, if that fails): the loss of the fast phase and of the
    compiled online update.

    :param policy: the policy whose critics (and targets) the loss reads
    :param n_target: RedQ's target minimum over this many critics (``None``: all)
    :param compile: run the loss compiled
    """

    def __init__(self, policy: SPEQPolicy, n_target: int | None, compile: bool = False):
        self.policy = policy
        self.critic: DropoutEnsembleCritic = policy.critic
        self.critic_target: DropoutEnsembleCritic = policy.critic_target
        self.n_target = n_target
        self.params: list[th.Tensor] = list(self.critic.parameters())
        self.target_params: list[th.Tensor] = list(self.critic_target.parameters())
        self.n_layers = len(self.critic.weights)
        # masks are consumed by one update before the next is drawn, so their buffers can be reused
        self.sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.target_sampler = MaskSampler(self.critic.dropout_rate, self.critic.dropout_method, reuse=True)
        self.loss_fn: Callable[..., th.Tensor] = (compiled_phase_loss(policy.device) if compile else None) or phase_loss
        #: whether the loss runs compiled (False after a failed compilation)
        self.compiled = self.loss_fn is not phase_loss

    def __call__(self, rows: th.Tensor, widths: tuple[int, ...], ent_coef: th.Tensor) -> th.Tensor:
        """The critic loss on ``rows`` (``(batch, sum(widths))``) with entropy coefficient ``ent_coef``."""
        batch = rows.shape[0]
        noise = th.randn(batch, widths[1], device=rows.device)
        subset = target_subset(self.critic.n_critics, self.n_target, rows.device)
        masks = self.critic.dropout_masks(batch, sampler=self.sampler)
        target_masks = self.critic_target.dropout_masks(batch, sampler=self.target_sampler)
        args = (self.params, self.target_params, rows, noise, masks, target_masks, ent_coef, subset)
        try:
            return self.loss_fn(*args, widths, self.n_layers)
        except Exception as error:
            if not self.compiled:
                raise
            # compiling needs a working C++ toolchain; never fail a run over it
            _COMPILE_FAILED.append(repr(error))
            warnings.warn(f"SPEQ: torch.compile of the phase update failed ({error!r}); using the eager update")
            self.loss_fn = phase_loss
            self.compiled = False
            return phase_loss(*args, widths, self.n_layers)

    def on_batch(self, replay_data: ReplayBufferSamples, gamma: float, ent_coef: th.Tensor) -> th.Tensor:
        """The critic loss on a batch sampled from the buffer (the compiled online update)."""
        discounts = replay_data.discounts if replay_data.discounts is not None else gamma
        batch = (replay_data.observations, replay_data.next_observations, replay_data.actions, replay_data.rewards)
        rows, widths = transition_rows(self.policy, *batch, (1 - replay_data.dones) * discounts)
        return self(rows, widths, ent_coef)


def fast_path_unsupported(policy: SPEQPolicy, buffer: ReplayBuffer | None, settings: PhaseSettings) -> str | None:
    """Why :class:`FastStabilization` cannot run this phase (``None``: it can)."""
    if type(buffer) not in (ReplayBuffer, DictReplayBuffer):
        return f"replay buffer class {type(buffer).__name__}"
    if buffer.optimize_memory_usage:  # type: ignore[union-attr]
        return "optimize_memory_usage=True"
    if settings.updates != "critic":
        return f"stabilization_updates={settings.updates!r}"
    return row_loss_unsupported(policy, settings.use_sde)


def phase_paths(policy: SPEQPolicy, buffer: ReplayBuffer | None, settings: PhaseSettings) -> dict[str, Any]:
    """The path a phase takes (``"fast"`` or ``"reference"``), why not the fast one when asked, and whether compiled."""
    fallback = fast_path_unsupported(policy, buffer, settings) if settings.impl == "fast" else None
    return {
        "phase_path": "fast" if settings.impl == "fast" and fallback is None else "reference",
        "phase_fallback": fallback,
        "phase_compile": wants_compile(settings.compile, policy.device, settings.n_updates, COMPILE_MIN_UPDATES),
    }


class FastStabilization:
    """
    The fast path of a phase: the buffer frozen into one device tensor of :func:`transition_rows` (exact in
    distribution, since the actor cannot change during a phase), one gather per mini-batch, the loss a
    :class:`RowCriticLoss`.

    :param model: the model whose critics the phase trains
    :param settings: the phase's settings
    :param compile: run the loss compiled
    """

    def __init__(self, model: PhaseModel, settings: PhaseSettings, compile: bool = False):
        buffer = model.replay_buffer  # one that fast_path_unsupported() accepts
        assert buffer is not None
        policy = cast(SPEQPolicy, model.policy)
        self.loss = RowCriticLoss(policy, settings.n_target_critics, compile)
        self.optimizer = policy.critic.optimizer
        self.device = policy.device
        self.batch_size = settings.batch_size
        self.tau = settings.tau
        self.ent_coef = model.current_ent_coef()
        self.n_envs = buffer.n_envs
        self.upper_bound = buffer.size()
        self.table, self.widths = self._freeze(policy, buffer, model._vec_normalize_env, settings.gamma)

    @property
    def compiled(self) -> bool:
        """Whether the loss runs compiled (``False`` after a failed compilation)."""
        return self.loss.compiled

    @th.no_grad()
    def _freeze(
        self, policy: SPEQPolicy, buffer: ReplayBuffer, vec_normalize: VecNormalize | None, gamma: float
    ) -> tuple[th.Tensor, tuple[int, ...]]:
        pos = np.repeat(np.arange(self.upper_bound), self.n_envs)
        env = np.tile(np.arange(self.n_envs), self.upper_bound)
        chunks = []
        for start in range(0, len(pos), _CHUNK):
            part = slice(start, start + _CHUNK)
            data = transitions(buffer, pos[part], env[part], vec_normalize)
            obs = obs_as_tensor(data["obs"], self.device)
            next_obs = obs_as_tensor(data["next_obs"], self.device)
            actions, rewards = (th.as_tensor(data[key], device=self.device) for key in ("actions", "rewards"))
            discounts = gamma * (1.0 - th.as_tensor(data["dones"], device=self.device))
            rows, widths = transition_rows(policy, obs, next_obs, actions, rewards, discounts)
            chunks.append(rows)
        return th.cat(chunks), widths

    def sample_indices(self) -> th.Tensor:
        """
        Row indices of one uniform mini-batch over the buffer: on CPU drawn as SB3's ``ReplayBuffer.sample`` draws
        them (the same batches for a seed), on GPU on the device.
        """
        if self.device.type == "cpu":
            batch_inds = np.random.randint(0, self.upper_bound, size=self.batch_size)
            if self.n_envs == 1:  # numpy draws nothing for a range of one value: same stream
                return th.from_numpy(batch_inds)
            env_inds = np.random.randint(0, high=self.n_envs, size=(self.batch_size,))
            return th.from_numpy(batch_inds * self.n_envs + env_inds)
        picks = th.randint(0, self.upper_bound, (self.batch_size,), device=self.device)
        return picks * self.n_envs + th.randint(0, self.n_envs, (self.batch_size,), device=self.device)

    def step(self, check_finite: bool = True) -> th.Tensor:
        """One update on a uniform mini-batch of the buffer; returns the loss."""
        return self.update(self.sample_indices(), check_finite)

    def update(self, indices: th.Tensor, check_finite: bool = True) -> th.Tensor:
        """One critic update on the frozen buffer's rows ``indices`` (:func:`reference_update`'s)."""
        loss = self.loss(self.table.index_select(0, indices), self.widths, self.ent_coef)
        critic_step(loss, self.optimizer, self.loss.params, self.loss.target_params, self.tau, check_finite)
        return loss.detach()
