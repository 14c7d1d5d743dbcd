"""SPEQ: SAC at UTD 1 with dropout critics and periodic offline stabilization phases."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule, TrainFreq
from stable_baselines3.common.utils import polyak_update

from sb3_speq.common import schedule
from sb3_speq.common.checks import NonFiniteLoss, NonFiniteLossError, init_arguments
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.common.early_stopping import EarlyStopping
from sb3_speq.common.phase import PhaseSettings, critic_step
from sb3_speq.common.stabilization import OfflineStabilization
from sb3_speq.speq import losses
from sb3_speq.speq.checks import check_settings
from sb3_speq.speq.losses import FastStabilization, RowCriticLoss
from sb3_speq.speq.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, SPEQPolicy

SelfSPEQ = TypeVar("SelfSPEQ", bound="SPEQ")


class SPEQ(OfflineStabilization, SAC):
    """
    Offline Stabilization Phases for Efficient Q-Learning (SPEQ): SAC at an update-to-data ratio of 1
    with dropout + LayerNorm critics (as in DroQ) and, every ``stabilization_freq`` env steps (F), an
    offline stabilization phase of ``stabilization_steps`` (N) critic-only updates on the fixed
    replay buffer.

    Paper: Romeo, Macaluso, Sestini, Bagdanov, "SPEQ: Offline Stabilization Phases for Efficient
    Q-Learning in High Update-To-Data Ratio Reinforcement Learning", RLC 2025.
    Reference implementation: https://github.com/CarloRomeo427/SPEQ

    The defaults are the paper's settings shared by every environment; the per-environment ones
    (target entropy, dropout rate) are in ``hyperparams/speq.yml`` and :mod:`sb3_speq.presets`.

    :param policy: The policy model to use (``MlpPolicy``, ``CnnPolicy``, ``MultiInputPolicy``)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for the Adam optimizers (critics, actor, entropy coefficient)
    :param buffer_size: size of the replay buffer
    :param learning_starts: random-action steps before learning (and before the first phase)
    :param batch_size: mini-batch size, online and in phases
    :param tau: the soft (Polyak) target update coefficient in [0, 1], online and in phases
    :param gamma: the discount factor
    :param train_freq: update the model every ``train_freq`` steps
    :param gradient_steps: critic updates per rollout online (the UTD ratio; 1 for SPEQ)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: replay buffer class (phases take the reference path for other classes than SB3's)
    :param replay_buffer_kwargs: keyword arguments for the replay buffer
    :param optimize_memory_usage: memory-efficient replay buffer variant (phases: reference path)
    :param n_steps: n-step returns (phases: reference path)
    :param ent_coef: entropy coefficient, ``"auto"`` to learn it
    :param target_update_interval: online target update interval (phases update the targets every update)
    :param target_entropy: target entropy when learning ``ent_coef``
    :param use_sde: whether to use gSDE instead of action noise exploration
    :param sde_sample_freq: sample a new gSDE noise matrix every n steps
    :param use_sde_at_warmup: whether to use gSDE instead of uniform sampling during warm up
    :param stabilization_freq: the paper's F: a phase each time ``num_timesteps`` crosses a multiple of it (0: none)
    :param stabilization_steps: the paper's N: critic updates per phase
    :param stabilization_impl: ``"fast"`` (a frozen buffer) or ``"reference"`` (SB3's sampler): the same update
    :param stabilization_compile: ``torch.compile`` the phase's loss: ``True``, ``False``, ``"auto"`` (CPU, N >= 10,000)
    :param stabilization_updates: ``"critic"`` (the paper), or the ablations ``"critic_actor"`` and ``"actor"``
    :param online_compile: run the online critic loss as the phase's compiled loss: ``True``, ``False``,
        ``"auto"`` (CPU, more than one critic update per rollout: DroQ, RedQ, SMR); the same update in distribution
    :param policy_delay: update the actor and alpha once every ``policy_delay`` online critic updates
    :param sample_reuse: SMR's M: each sampled online batch is used for this many updates
    :param actor_q_reduction: the actor loss's reduction over critics: ``"mean"`` (the authors') or ``"min"`` (SB3)
    :param n_target_critics: RedQ's target minimum over a random subset of this many critics (``None``: all)
    :param exploration: ``"sample"`` (SAC, the paper) or ``"mean"`` (the mean action plus ``action_noise``: SMR)
    :param early_stopping: adaptive phases (not in the paper): the convergence rule's
        :class:`~sb3_speq.common.early_stopping.EarlyStopping` (or a dict of its fields); N stays the maximum
    :param stats_window_size: window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy (see :class:`SPEQPolicy`)
    :param verbose: 0 no output, 1 info (one line per phase), 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[assignment]
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: SPEQPolicy
    early_stopping: EarlyStopping | None
    #: the compiled online critic loss (``online_compile``), made on first use
    _row_loss: RowCriticLoss | None

    def __init__(
        self,
        policy: str | type[SPEQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = schedule.LEARNING_STARTS,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stabilization_freq: int = schedule.STABILIZATION_FREQ,
        stabilization_steps: int = schedule.STABILIZATION_STEPS,
        stabilization_impl: str = "fast",
        stabilization_compile: bool | str = "auto",
        stabilization_updates: str = "critic",
        online_compile: bool | str = "auto",
        policy_delay: int = 1,
        sample_reuse: int = 1,
        actor_q_reduction: str = "mean",
        n_target_critics: int | None = None,
        exploration: str = "sample",
        early_stopping: EarlyStopping | dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        env = maybe_make_env(env, verbose)
        if env is not None and not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"env: SPEQ needs a continuous (Box) action space, got {env.action_space!r}")
        self._init_stabilization(stabilization_freq, stabilization_steps, stabilization_updates)
        self.stabilization_impl = stabilization_impl
        self.stabilization_compile = stabilization_compile
        self.online_compile = online_compile
        self.policy_delay = policy_delay
        self.sample_reuse = sample_reuse
        self.actor_q_reduction = actor_q_reduction
        self.n_target_critics = n_target_critics
        self.exploration = exploration
        self.early_stopping = early_stopping  # type: ignore[assignment]  # parsed and checked in _setup_model
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    def _read_settings(self) -> None:
        """
        Every setting checked as the constructor checks it (``early_stopping`` parsed), before the model is built
        and at each ``learn()``; there, the online critic loss chosen again for them.
        """
        self.early_stopping = EarlyStopping.parse(self.early_stopping)
        check_settings(vars(self), SPEQPolicy)
        if getattr(self, "policy", None) is not None:
            self._choose_online_loss()

    def phase_settings(self, n_updates: int) -> PhaseSettings:
        """The settings a phase of ``n_updates`` updates reads, as they stand now."""
        return PhaseSettings(
            n_updates=n_updates,
            batch_size=self.batch_size,
            tau=self.tau,
            gamma=self.gamma,
            updates=self.stabilization_updates,
            impl=self.stabilization_impl,
            compile=self.stabilization_compile,
            early_stopping=self.early_stopping,
            n_target_critics=self.n_target_critics,
            use_sde=self.use_sde,
        )

    def phase_paths(self, settings: PhaseSettings) -> dict[str, Any]:
        return losses.phase_paths(self.policy, self.replay_buffer, settings)

    def fast_update(self, settings: PhaseSettings, compile: bool) -> FastStabilization:
        return FastStabilization(self, settings, compile)

    def effective_paths(self) -> dict[str, Any]:
        """
        Which code paths this model's updates take under its current settings (what a run records beside its
        results): ``phase_path`` ``"fast"`` or ``"reference"`` (``phase_fallback``: why, when ``"fast"`` was asked
        for), ``phase_compile`` (for phases of N updates), ``online_compile`` (``True`` once the compiled online
        loss ran; ``False`` after a failed compilation) and ``dropout_method`` (``"sparse"``, ``"torch"`` or
        ``"none"``).
        """
        sampler = MaskSampler(self.policy.dropout_rate, self.policy.dropout_method)
        return {
            **self.phase_paths(self.phase_settings(self.stabilization_steps)),
            "online_compile": self._row_loss is not None and self._row_loss.compiled,
            "dropout_method": "none" if sampler.p == 0.0 else ("sparse" if sampler.sparse(self.device) else "torch"),
        }

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Online SAC updates: ``gradient_steps`` batches, each used ``sample_reuse`` times, actor every ``policy_delay``."""
        self.policy.set_training_mode(True)
        self.critic_target.set_training_mode(self.policy.target_dropout)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.ent_coef_optimizer]
        self._update_learning_rate([optimizer for optimizer in optimizers if optimizer is not None])
        logs: dict[str, list[float]] = {"ent_coef": [], "critic_loss": [], "actor_loss": [], "ent_coef_loss": []}
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            polyak = gradient_step % self.target_update_interval == 0
            targets = self.critic_target.parameters() if polyak else None
            for _ in range(self.sample_reuse):
                if self.use_sde:
                    self.actor.reset_noise()
                logs["ent_coef"].append(self.current_ent_coef().item())
                loss = self._critic_loss(replay_data, self._row_loss)
                try:
                    value = critic_step(loss, self.critic.optimizer, self.critic.parameters(), targets, self.tau)
                except NonFiniteLoss as error:
                    raise NonFiniteLossError(f"online {error} at timestep {self.num_timesteps}") from None
                logs["critic_loss"].append(value)
                self.critic_updates_online += 1
                if self.critic_updates_online % self.policy_delay == 0:
                    self._actor_update(replay_data, logs)
                    self.actor_updates += 1
                if polyak:
                    polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in logs.items():
            if values:
                self.logger.record(f"train/{key}", np.mean(values))
        self._record_counters()

    def _choose_online_loss(self) -> None:
        """
        The online critic loss, chosen once per setup and ``learn()``: the compiled :class:`RowCriticLoss` where
        ``online_compile`` asks for it for this many critic updates per rollout and the policy allows it (kept once
        made), else SB3's eager loss (``None``; with a warning when ``online_compile=True`` cannot be honoured).
        """
        # gradient_steps=-1: as many updates as env steps in the rollout (SB3)
        rollout = self.train_freq.frequency if isinstance(self.train_freq, TrainFreq) else 1
        per_rollout = (self.gradient_steps if self.gradient_steps > 0 else rollout * self.n_envs) * self.sample_reuse
        reason = losses.row_loss_unsupported(self.policy, self.use_sde)
        if not losses.wants_compile(self.online_compile, self.device, per_rollout, losses.ONLINE_COMPILE_MIN_UPDATES):
            self._row_loss = None
        elif reason is not None:
            if self.online_compile is True:
                warnings.warn(f"SPEQ: online_compile=True, but the online critic loss runs eager ({reason})")
            self._row_loss = None
        else:
            self._row_loss = self._row_loss or RowCriticLoss(self.policy, self.n_target_critics, compile=True)

    def _critic_loss(self, replay_data: ReplayBufferSamples, row_loss: RowCriticLoss | None = None) -> th.Tensor:
        """
        SAC's critic loss on a batch (SPEQ's critics, RedQ's target subset), online and in the reference phase;
        with ``row_loss``, the same loss as the fast phase computes it (compiled).
        """
        if row_loss is not None:
            return row_loss.on_batch(replay_data, self.gamma, self.current_ent_coef())
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_q = th.stack(self.critic_target(replay_data.next_observations, next_actions))
            subset = losses.target_subset(next_q.shape[0], self.n_target_critics, next_q.device)
            discount = (1 - replay_data.dones) * discounts
            target_q = losses.td_target(
                replay_data.rewards, discount, next_q, next_log_prob.reshape(-1, 1), self.current_ent_coef(), subset
            )
        return losses.critic_loss(th.stack(self.critic(replay_data.observations, replay_data.actions)), target_q)

    def _actor_update(self, replay_data: ReplayBufferSamples, logs: dict[str, list[float]] | None = None) -> None:
        """
        One SAC actor update and, when alpha is learned, one entropy-coefficient update; losses go to ``logs``. The
        caller counts it (``train()`` online, ``stabilize()`` for a phase's).
        """
        logs = {"actor_loss": [], "ent_coef_loss": []} if logs is None else logs
        ent_coef = self.current_ent_coef()
        actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
        log_prob = log_prob.reshape(-1, 1)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
            logs["ent_coef_loss"].append(ent_coef_loss.item())
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
        q_pi = th.stack(self.critic(replay_data.observations, actions_pi))
        q_pi = q_pi.mean(dim=0) if self.actor_q_reduction == "mean" else q_pi.min(dim=0).values
        actor_loss = (ent_coef * log_prob - q_pi).mean()
        logs["actor_loss"].append(actor_loss.item())
        self.actor.optimizer.zero_grad()
        # the actor's gradients only: SB3 computes the critics' and then discards them
        actor_loss.backward(inputs=self._actor_params)
        self.actor.optimizer.step()

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.exploration == "sample" or self.num_timesteps < learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        # "mean": the deterministic action plus the action noise, clipped (SMR's exploration)
        assert self._last_obs is not None
        unscaled_action, _ = self.predict(self._last_obs, deterministic=True)
        scaled_action = self.policy.scale_action(unscaled_action)
        if action_noise is not None:
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def _setup_model(self) -> None:
        # the settings are read and checked first (OfflineStabilization._setup_model); SPEQ.load() sets the saved
        # attributes and its overrides before this
        super()._setup_model()
        self._actor_params = [p for group in self.actor.optimizer.param_groups for p in group["params"]]
        self._row_loss = None
        self._choose_online_loss()
        if type(self.ent_coef_optimizer) is th.optim.Adam and self.log_ent_coef is not None:
            # SB3's Adam for log(alpha), as one fused kernel (same update rule)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)

    @classmethod
    def load(
        cls: type[SelfSPEQ],
        path: str | Path | Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfSPEQ:
        """SB3's ``load``; overrides must be constructor arguments and are checked as the constructor checks them."""
        unknown = sorted(set(kwargs) - init_arguments(cls))
        if unknown:
            raise ValueError(f"{cls.__name__}.load: {unknown} are not {cls.__name__} arguments (see help({cls.__name__}))")
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        # rebuilt from the policy, never saved
        return [*super()._excluded_save_params(), "_actor_params", "_row_loss"]


__all__ = ["SPEQ", "NonFiniteLossError"]
