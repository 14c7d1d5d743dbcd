"""SPEQ: SAC at UTD 1 with dropout critics and periodic offline stabilization phases."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule, TrainFrequencyUnit
from stable_baselines3.common.utils import configure_logger, polyak_update
from stable_baselines3.common.vec_env import VecEnv

from sb3_speq.common.diagnostics import q_bias
from sb3_speq.speq import losses
from sb3_speq.speq.early_stopping import METRICS, EarlyStopping, PhaseValidation
from sb3_speq.speq.losses import NonFiniteLoss, target_subset, td_target
from sb3_speq.speq.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, SPEQPolicy
from sb3_speq.speq.schedule import StabilizationCallback
from sb3_speq.speq.stabilization import FastStabilization, fast_path_unsupported, reference_update

SelfSPEQ = TypeVar("SelfSPEQ", bound="SPEQ")
#: ``stabilization_compile="auto"`` compiles phases of at least this many updates (on CPU)
COMPILE_MIN_UPDATES = 10_000

STABILIZATION_IMPLS = ("fast", "reference")
EXPLORATIONS = ("sample", "mean")
STABILIZATION_UPDATES = ("critic", "critic_actor", "actor")
ACTOR_Q_REDUCTIONS = ("mean", "min")


class NonFiniteLossError(RuntimeError):
    """A critic loss became NaN or infinite; training stopped before stepping on it."""


def _check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


class SPEQ(SAC):
    """
    Offline Stabilization Phases for Efficient Q-Learning (SPEQ).

    SAC at an update-to-data ratio of 1 with dropout + LayerNorm critics (as in DroQ) and, every
    ``stabilization_freq`` env steps (F), an offline stabilization phase of ``stabilization_steps``
    (N) critic-only updates on the fixed replay buffer.

    Paper: Romeo, Macaluso, Sestini, Bagdanov, "SPEQ: Offline Stabilization Phases for Efficient
    Q-Learning in High Update-To-Data Ratio Reinforcement Learning", RLC 2025.
    Reference implementation: https://github.com/CarloRomeo427/SPEQ

    Parameters not listed here are SB3 SAC's and mean the same thing. The defaults are the paper's
    settings shared by every environment (``learning_starts=5000`` random steps, F = 10,000,
    N = 75,000, SAC's learning rate, batch size, gamma and tau). Per-environment settings (the MBPO
    target entropy, the critics' dropout rate) live where SB3 keeps them, in the RL Zoo file
    ``hyperparams/speq.yml`` and in :mod:`sb3_speq.presets`; the class defaults are SB3's target
    entropy (``-dim(A)``) and a dropout rate of 0.01.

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
    :param replay_buffer_class: replay buffer class (phases use the fast path for SB3's
        ``ReplayBuffer`` and ``DictReplayBuffer``, the reference path for others)
    :param replay_buffer_kwargs: keyword arguments for the replay buffer
    :param optimize_memory_usage: memory-efficient replay buffer variant (phases then use the
        reference path)
    :param n_steps: n-step returns (phases then use the reference path)
    :param ent_coef: entropy coefficient, ``"auto"`` to learn it
    :param target_update_interval: online target update interval, in gradient steps (phases update
        the targets after every update, as the authors' code does)
    :param target_entropy: target entropy when learning ``ent_coef``
    :param use_sde: whether to use gSDE instead of action noise exploration
    :param sde_sample_freq: sample a new gSDE noise matrix every n steps
    :param use_sde_at_warmup: whether to use gSDE instead of uniform sampling during warm up
    :param stabilization_freq: the paper's F: a phase runs each time ``num_timesteps`` crosses a
        multiple of it (0 disables phases, which leaves SAC with dropout critics, i.e. DroQ's
        architecture at UTD ``gradient_steps``)
    :param stabilization_steps: the paper's N: critic updates per phase
    :param stabilization_impl: how a phase runs its updates: ``"fast"`` (default: the buffer frozen
        into one device tensor, the frozen actor's Gaussian precomputed) or ``"reference"`` (SB3's
        ``replay_buffer.sample`` and the online critic update, kept to test the fast one against).
        Both compute the same update from the same forward pass and loss; online training is the
        same for both
    :param stabilization_compile: compute the phase's loss (and, through autograd, its gradient)
        with ``torch.compile`` (same computation, fused loops; CUDA graphs on GPU; see
        docs/performance.md): ``True``,
        ``False``, or ``"auto"`` (default): on CPU for phases of at least 10,000 updates, where the
        few seconds of compilation (once per process) pay for themselves. Falls back to the eager
        update, with a warning, when compilation fails (e.g. no C++ compiler)
    :param stabilization_updates: what a phase updates: ``"critic"`` (the paper), or the
        supplementary ablations ``"critic_actor"`` (the policy and alpha too) and ``"actor"`` (only
        the policy and alpha); the ablations use the reference update
    :param policy_delay: update the actor and entropy coefficient once every ``policy_delay``
        online critic updates (DroQ's policy delay; 1 for SPEQ)
    :param sample_reuse: SMR's M: each sampled online batch is used for this many consecutive
        critic (and actor, alpha, target) updates (1: no reuse)
    :param actor_q_reduction: how the actor loss combines the critics: ``"mean"`` (the authors'
        and DroQ's code) or ``"min"`` (SB3 SAC)
    :param n_target_critics: RedQ-style in-target minimisation over a random subset of this many
        target critics, resampled every update (``None``: all critics, as in SAC and SPEQ)
    :param stabilization_patience: adaptive stabilization (not in the paper; ``None``, the default,
        runs N updates per phase as the paper does): stop a phase once its held-out validation
        metric has not improved for this many updates; ``stabilization_steps`` (N) stays the
        maximum. See :mod:`sb3_speq.speq.early_stopping` and docs/adaptive.md
    :param stabilization_check_freq: updates between two checks of the validation metric
    :param stabilization_min_steps: a warm-up of this many updates at the start of each phase: no
        early stop before it ends, and no check within it counts as the best (so restoring the best
        critics keeps at least these updates)
    :param stabilization_min_delta: the relative improvement that counts:
        ``best - value > min_delta * |best|``
    :param stabilization_metric: ``"td"`` (the online critics' TD error on the validation set
        against the usual target) or ``"policy"`` (the validation policy loss, as the authors' code)
    :param stabilization_val_fraction: share of the buffer held out as the phase's validation set
        (at least 1,280 and at most 20,000 transitions, at most half the buffer)
    :param stabilization_restore_best: restore the critics and targets of the best check when a
        phase ends (early or at N)
    :param exploration: how actions are chosen after ``learning_starts``: ``"sample"`` (SAC's
        sampling from the policy, the paper) or ``"mean"`` (the deterministic mean plus
        ``action_noise``, clipped; the SMR reference code's exploration with
        ``NormalActionNoise(0, 0.1)``)
    :param stats_window_size: window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy, e.g. ``dropout_rate``,
        ``layer_norm``, ``target_dropout`` (see :class:`SPEQPolicy`)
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

    def __init__(
        self,
        policy: str | type[SPEQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 5_000,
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
        stabilization_freq: int = 10_000,
        stabilization_steps: int = 75_000,
        stabilization_impl: str = "fast",
        stabilization_compile: bool | str = "auto",
        stabilization_updates: str = "critic",
        policy_delay: int = 1,
        sample_reuse: int = 1,
        actor_q_reduction: str = "mean",
        n_target_critics: int | None = None,
        exploration: str = "sample",
        stabilization_patience: int | None = None,
        stabilization_check_freq: int = 1_000,
        stabilization_min_steps: int = 0,
        stabilization_min_delta: float = 0.0,
        stabilization_metric: str = "td",
        stabilization_val_fraction: float = 0.05,
        stabilization_restore_best: bool = True,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        _check_int("stabilization_freq", stabilization_freq, 0)
        _check_int("stabilization_steps", stabilization_steps, 0)
        _check_int("policy_delay", policy_delay, 1)
        _check_int("sample_reuse", sample_reuse, 1)
        if stabilization_updates not in STABILIZATION_UPDATES:
            raise ValueError(f"stabilization_updates must be one of {STABILIZATION_UPDATES}, got {stabilization_updates!r}")
        _check_int("batch_size", batch_size, 1)
        _check_int("learning_starts", learning_starts, 0)
        if stabilization_impl not in STABILIZATION_IMPLS:
            raise ValueError(f"stabilization_impl must be one of {STABILIZATION_IMPLS}, got {stabilization_impl!r}")
        if stabilization_compile not in (True, False, "auto"):
            raise ValueError(f"stabilization_compile must be True, False or 'auto', got {stabilization_compile!r}")
        if actor_q_reduction not in ACTOR_Q_REDUCTIONS:
            raise ValueError(f"actor_q_reduction must be one of {ACTOR_Q_REDUCTIONS}, got {actor_q_reduction!r}")
        if n_target_critics is not None:
            _check_int("n_target_critics", n_target_critics, 1)
            n_critics = (policy_kwargs or {}).get("n_critics", 2)
            if n_target_critics > n_critics:
                raise ValueError(
                    f"n_target_critics must be <= policy_kwargs['n_critics'] ({n_critics}), got {n_target_critics}"
                )
        dropout_rate = (policy_kwargs or {}).get("dropout_rate", 0.01)
        if not isinstance(dropout_rate, float | int) or not 0.0 <= dropout_rate < 1.0:
            raise ValueError(f"policy_kwargs['dropout_rate'] must be in [0, 1), got {dropout_rate!r}")
        if isinstance(tau, bool) or not isinstance(tau, float | int) or not 0.0 <= tau <= 1.0:
            raise ValueError(f"tau must be a number in [0, 1], got {tau!r}")
        if stabilization_patience is not None:
            _check_int("stabilization_patience", stabilization_patience, 1)
        _check_int("stabilization_check_freq", stabilization_check_freq, 1)
        _check_int("stabilization_min_steps", stabilization_min_steps, 0)
        if (
            isinstance(stabilization_min_delta, bool)
            or not isinstance(stabilization_min_delta, float | int)
            or not (stabilization_min_delta >= 0)
        ):
            raise ValueError(f"stabilization_min_delta must be a number >= 0, got {stabilization_min_delta!r}")
        if stabilization_metric not in METRICS:
            raise ValueError(f"stabilization_metric must be one of {METRICS}, got {stabilization_metric!r}")
        if (
            isinstance(stabilization_val_fraction, bool)
            or not isinstance(stabilization_val_fraction, float | int)
            or not 0.0 < stabilization_val_fraction <= 0.5
        ):
            raise ValueError(f"stabilization_val_fraction must be in (0, 0.5], got {stabilization_val_fraction!r}")
        if not isinstance(stabilization_restore_best, bool):
            raise ValueError(f"stabilization_restore_best must be True or False, got {stabilization_restore_best!r}")
        if exploration not in EXPLORATIONS:
            raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {exploration!r}")
        if isinstance(policy, type) and not issubclass(policy, SPEQPolicy):
            raise ValueError(
                f"policy must be one of {sorted(self.policy_aliases)} or a SPEQPolicy subclass, got {policy.__name__}: "
                "SPEQ needs its dropout critics. A SAC checkpoint cannot be loaded as SPEQ; load it with SAC.load(), "
                "or train SPEQ from scratch"
            )
        if isinstance(env, str):
            env = maybe_make_env(env, verbose)
        if env is not None:
            action_space = env.action_space
            if not isinstance(action_space, spaces.Box):
                raise ValueError(f"env: SPEQ needs a continuous (Box) action space, got {action_space!r}")
        self.stabilization_freq = int(stabilization_freq)
        self.stabilization_steps = int(stabilization_steps)
        self.stabilization_impl = stabilization_impl
        self.stabilization_compile = stabilization_compile
        self.stabilization_updates = stabilization_updates
        self.policy_delay = policy_delay
        self.sample_reuse = sample_reuse
        self.actor_q_reduction = actor_q_reduction
        self.n_target_critics = n_target_critics
        self.exploration = exploration
        self.stabilization_patience = stabilization_patience
        self.stabilization_check_freq = stabilization_check_freq
        self.stabilization_min_steps = stabilization_min_steps
        self.stabilization_min_delta = float(stabilization_min_delta)
        self.stabilization_metric = stabilization_metric
        self.stabilization_val_fraction = float(stabilization_val_fraction)
        self.stabilization_restore_best = stabilization_restore_best
        #: phases due but not run yet (a callback stopped training at a boundary); saved with the model
        self.pending_stabilization_phases = 0
        # Accounting, saved with the model (the paper's Table 1 counts each network update once)
        self.n_stabilization_phases = 0
        self.critic_updates_online = 0
        self.critic_updates_stabilization = 0
        self.actor_updates = 0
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

    def _check_schedule(self, env: VecEnv) -> None:
        """F must not be crossed twice by one rollout, or phases would be skipped."""
        if self.stabilization_freq == 0:
            return
        freq = self.train_freq
        steps = freq if isinstance(freq, int) else freq[0] if isinstance(freq, tuple) else freq.frequency
        unit = "step" if isinstance(freq, int) else freq[1] if isinstance(freq, tuple) else freq.unit
        unit = unit.value if isinstance(unit, TrainFrequencyUnit) else unit  # a TrainFreq once set up
        if unit == TrainFrequencyUnit.STEP.value and self.stabilization_freq < int(steps) * env.num_envs:
            raise ValueError(
                f"stabilization_freq must be >= train_freq steps x n_envs ({int(steps)} x {env.num_envs}), "
                f"got {self.stabilization_freq}"
            )

    # ----------------------------------------------------------------------------------- accounting

    @property
    def critic_updates(self) -> int:
        """Critic mini-batch updates so far, online and in phases (each updates every critic)."""
        return self.critic_updates_online + self.critic_updates_stabilization

    @property
    def total_gradient_steps(self) -> int:
        """
        Gradient steps counted as the paper's Table 1 counts them: each update of each network
        once (``n_critics`` per critic update, one per actor update; the entropy coefficient is not
        a network). SAC for 300k steps: 0.9M; SPEQ with F = 10k, N = 75k: 5.4M.
        """
        return self.policy.critic.n_critics * self.critic_updates + self.actor_updates

    @property
    def early_stopping(self) -> EarlyStopping | None:
        """The phase's early-stopping settings, ``None`` for phases of exactly N updates (the paper)."""
        if self.stabilization_patience is None:
            return None
        return EarlyStopping(
            patience=self.stabilization_patience,
            check_freq=self.stabilization_check_freq,
            min_steps=self.stabilization_min_steps,
            min_delta=self.stabilization_min_delta,
            metric=self.stabilization_metric,
            fraction=self.stabilization_val_fraction,
            restore_best=self.stabilization_restore_best,
        )

    def current_ent_coef(self) -> th.Tensor:
        """The entropy coefficient alpha as a detached tensor (frozen during phases)."""
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def _record_counters(self) -> None:
        for prefix in ("train", "speq"):
            self.logger.record(f"{prefix}/total_gradient_steps", self.total_gradient_steps)
        self.logger.record("speq/n_stabilization_phases", self.n_stabilization_phases)
        self.logger.record("speq/critic_updates_online", self.critic_updates_online)
        self.logger.record("speq/critic_updates_stabilization", self.critic_updates_stabilization)
        self.logger.record("speq/actor_updates", self.actor_updates)

    # ------------------------------------------------------------------------------ online training

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        Online SAC updates: ``gradient_steps`` sampled batches (the UTD ratio), each used for
        ``sample_reuse`` critic updates (SMR), the actor and alpha updated every ``policy_delay``
        critic updates, targets every ``target_update_interval``.
        """
        self.policy.set_training_mode(True)
        self.critic_target.set_training_mode(self.policy.target_dropout)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coefs, critic_losses = [], []
        actor_losses: list[float] = []
        ent_coef_losses: list[float] = []
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            for _ in range(self.sample_reuse):
                if self.use_sde:
                    self.actor.reset_noise()
                ent_coefs.append(self.current_ent_coef().item())
                polyak = gradient_step % self.target_update_interval == 0
                critic_losses.append(self._critic_update(replay_data, polyak=polyak))
                if not np.isfinite(critic_losses[-1]):
                    raise NonFiniteLossError(f"online critic loss is {critic_losses[-1]} at timestep {self.num_timesteps}")
                self.critic_updates_online += 1
                if self.critic_updates_online % self.policy_delay == 0:
                    self._actor_update(replay_data, actor_losses, ent_coef_losses)
                if polyak:
                    polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self._record_counters()

    def _critic_update(self, replay_data: ReplayBufferSamples, check_finite: bool = True, polyak: bool = False) -> float:
        """
        One SAC critic update on a batch, and the Polyak step of the targets if ``polyak``; skips
        both and returns the loss if it is not finite.
        """
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        ent_coef = self.current_ent_coef()
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)

        def target(next_q: th.Tensor) -> th.Tensor:
            subset = target_subset(next_q.shape[0], self.n_target_critics, next_q.device)
            discount = (1 - replay_data.dones) * discounts
            return td_target(replay_data.rewards, discount, next_q, next_log_prob.reshape(-1, 1), ent_coef, subset)

        with th.no_grad():
            target_q = target(th.stack(self.critic_target(replay_data.next_observations, next_actions)))
        loss = losses.critic_loss(th.stack(self.critic(replay_data.observations, replay_data.actions)), target_q)
        value = loss.item()
        if check_finite and not np.isfinite(value):
            return value
        self.critic.optimizer.zero_grad()
        loss.backward()
        self.critic.optimizer.step()
        if polyak:
            with th.no_grad():  # SB3's polyak_update, as one foreach kernel
                th._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.tau)
        return value

    def _actor_update(self, replay_data: ReplayBufferSamples, actor_losses: list[float], ent_coef_losses: list[float]) -> None:
        """One SAC actor update and, when alpha is learned, one entropy-coefficient update."""
        ent_coef = self.current_ent_coef()
        actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
        log_prob = log_prob.reshape(-1, 1)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            assert isinstance(self.target_entropy, float)
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
            ent_coef_losses.append(ent_coef_loss.item())
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
        q_pi = th.stack(self.critic(replay_data.observations, actions_pi))
        q_pi = q_pi.mean(dim=0) if self.actor_q_reduction == "mean" else q_pi.min(dim=0).values
        actor_loss = (ent_coef * log_prob - q_pi).mean()
        actor_losses.append(actor_loss.item())
        self.actor.optimizer.zero_grad()
        # gradients for the actor only: the critics' weight gradients of this loss are never used
        # (SB3 computes and then discards them), so they are not computed
        actor_loss.backward(inputs=self._actor_params)
        self.actor.optimizer.step()
        self.actor_updates += 1

    # ------------------------------------------------------------------------ stabilization phase

    def stabilize(self, n_updates: int, progress_bar: bool = False) -> dict[str, float]:
        """
        Run one offline stabilization phase: ``n_updates`` critic-only updates on the replay buffer
        as it stands, no env interaction, actor and entropy coefficient frozen, targets Polyak-updated
        after every update, the critics' optimizer (and its Adam state) shared with online training.

        :param n_updates: number of critic updates (the paper's N)
        :param progress_bar: show a progress bar over the updates
        :return: the phase's statistics: ``updates`` (made: fewer than ``n_updates`` when the phase
            stopped early), ``seconds``, ``critic_loss_start`` and
            ``critic_loss_end`` (mean loss over the first and the last block of updates: 500, or
            ``stabilization_check_freq`` if smaller), ``compiled``
            (1.0 when the update ran compiled, see ``stabilization_compile``), ``q_bias_before`` and
            ``q_bias_after`` (the critics' mean estimate minus the discounted Monte-Carlo return on
            the buffer's last 10 episodes, :func:`sb3_speq.common.diagnostics.q_bias`), the same
            divided by ``|mc_return|`` (``normalized_q_bias_*``), and ``mc_return``; with early stopping
            (``stabilization_patience``) also ``val_first``, ``val_best``, ``val_last``,
            ``val_best_step``, ``val_checks``, ``stopped_early`` and ``val_seconds`` (the part of
            ``seconds`` spent validating)
        """
        _check_int("n_updates", n_updates, 0)
        if self.replay_buffer is None or self.replay_buffer.size() == 0:
            raise RuntimeError("stabilize() needs a non-empty replay buffer: collect transitions first")
        if getattr(self, "_logger", None) is None:
            # a model loaded (or built) without learn(): SB3 configures the logger in learn()
            self.set_logger(configure_logger(self.verbose, self.tensorboard_log, "SPEQ"))
        if n_updates == 0:  # nothing to do is not a phase
            nan = float("nan")
            return {"updates": 0.0, "seconds": 0.0, "critic_loss_start": nan, "critic_loss_end": nan, "compiled": 0.0,
                    "q_bias_before": nan, "q_bias_after": nan, "normalized_q_bias_before": nan,
                    "normalized_q_bias_after": nan, "mc_return": nan}  # fmt: skip
        bias_before = q_bias(self)
        start = time.perf_counter()
        phase = self.n_stabilization_phases + 1
        impl = self.stabilization_impl
        reason = fast_path_unsupported(self) if impl == "fast" else None
        if impl == "fast" and self.stabilization_updates != "critic":
            reason = f"stabilization_updates={self.stabilization_updates!r}"
        if reason is not None:
            if self.verbose >= 1 and not getattr(self, "_warned_fallback", False):
                print(f"SPEQ: stabilization uses the reference path ({reason})")
                self._warned_fallback = True
            impl = "reference"
        compiled = self.stabilization_compile is True or (
            self.stabilization_compile == "auto" and self.device.type == "cpu" and n_updates >= COMPILE_MIN_UPDATES
        )
        counts_critic = self.stabilization_updates != "actor"
        # On CPU reading the loss costs nothing, so every update checks it before its optimizer step;
        # on GPU that would synchronise every update, so losses stay on the device, checked per block.
        check_finite = self.device.type == "cpu"
        block_size = 500
        losses = th.empty(block_size, device=self.device)
        first_loss = last_loss = float("nan")
        fast: FastStabilization | None = None
        validation: PhaseValidation | None = None
        settings = self.early_stopping
        positions: np.ndarray | None = None
        pbar = None
        done = i = 0
        next_check = n_updates
        try:
            # everything the phase sets up is inside the try: after a failure anywhere (a missing
            # progress bar package, Ctrl-C, a bad loss) the modes and gradients are reset as after a phase
            self.policy.set_training_mode(True)
            self.critic_target.set_training_mode(self.policy.target_dropout)
            if self.stabilization_updates == "critic":
                self.actor.set_training_mode(False)
            if progress_bar:
                from tqdm.rich import tqdm

                pbar = tqdm(total=n_updates, desc=f"stabilization {phase}", leave=False)
            if impl == "fast":
                fast = FastStabilization(self, compile=compiled)
            if settings is not None:
                validation = PhaseValidation(self, settings)
                positions = validation.train_positions  # the validation set is held out of every batch
                validation.check(0)
                next_check = min(settings.check_freq, n_updates)
            while done < n_updates:
                block = min(block_size, n_updates - done, next_check - done)
                for i in range(block):
                    if fast is not None:
                        losses[i] = fast.update(fast.sample_indices(positions), check_finite)
                    else:
                        losses[i] = reference_update(self, check_finite, self.stabilization_updates, positions)
                    # counted as each update is applied, so an interrupted phase counts what it did
                    if counts_critic:
                        self.critic_updates_stabilization += 1
                values = losses[:block].cpu().numpy()
                bad = np.flatnonzero(~np.isfinite(values))
                if bad.size > 0:  # on GPU: the block up to the bad update was applied
                    raise NonFiniteLossError(
                        f"critic loss is {values[bad[0]]} in stabilization phase {phase} at update "
                        f"{done + int(bad[0]) + 1} of {n_updates}; training stopped (on GPU the block of updates "
                        "up to it was applied)"
                    )
                # windowed means: one batch's loss is too noisy to show the phase's curve
                if done == 0:
                    first_loss = float(values.mean())
                last_loss = float(values.mean())
                done += block
                if pbar is not None:
                    pbar.update(block)
                if validation is not None and done == next_check:
                    next_check = min(next_check + validation.settings.check_freq, n_updates)
                    if validation.check(done):
                        break
            if validation is not None:
                validation.finish(done)
        except NonFiniteLoss as error:  # on CPU: raised before the bad update's step
            raise NonFiniteLossError(
                f"critic loss is {error.value} in stabilization phase {phase} at update {done + i + 1} of {n_updates}; "
                "training stopped"
            ) from None
        finally:
            # whether the phase really ran compiled (compilation can fail and fall back)
            compiled = fast is not None and fast.compiled
            if fast is not None:
                fast.close()
            if pbar is not None:
                pbar.close()
            self.policy.set_training_mode(False)

        seconds = time.perf_counter() - start
        self.n_stabilization_phases = phase
        bias_after = q_bias(self)
        stats = {
            "updates": float(done),
            "seconds": seconds,
            "critic_loss_start": first_loss,
            "critic_loss_end": last_loss,
            "compiled": float(compiled),
            "q_bias_before": bias_before["bias"],
            "q_bias_after": bias_after["bias"],
            "normalized_q_bias_before": bias_before["normalized_bias"],
            "normalized_q_bias_after": bias_after["normalized_bias"],
            "mc_return": bias_after["mc_return"],
        }
        if validation is not None:
            stats.update(validation.summary())
        self.logger.record("speq/phase_updates", done)
        self.logger.record("speq/phase_seconds", seconds)
        self.logger.record("speq/phase_updates_per_second", done / seconds if seconds > 0 else 0.0)
        self.logger.record("speq/phase_critic_loss_start", first_loss)
        self.logger.record("speq/phase_critic_loss_end", last_loss)
        self.logger.record("speq/phase_compiled", int(compiled))
        for key in ("q_bias_before", "q_bias_after", "normalized_q_bias_before", "normalized_q_bias_after", "mc_return"):
            self.logger.record(f"speq/phase_{key}", stats[key])
        if validation is not None:
            for key in ("val_first", "val_best", "val_last", "val_best_step", "stopped_early", "val_seconds"):
                self.logger.record(f"speq/phase_{key}", stats[key])
        self._record_counters()
        if self.verbose >= 1:
            print(
                f"SPEQ stabilization phase {phase}: {done} critic updates in {seconds:.1f} s "
                f"(timestep {self.num_timesteps}, critic loss {first_loss:.4g} -> {last_loss:.4g}, "
                f"Q-bias {bias_before['bias']:.4g} -> {bias_after['bias']:.4g}" + (", compiled)" if compiled else ")"),
                file=sys.stdout,
            )
            if validation is not None:
                summary = validation.summary()
                best_step = summary["val_best_step"]  # nan when the phase ended within the warm-up
                restored = self.stabilization_restore_best and math.isfinite(best_step) and best_step != done
                print(
                    f"  validation {self.stabilization_metric}: {summary['val_first']:.4g} -> best {summary['val_best']:.4g} "
                    f"at update {best_step:.0f} -> {summary['val_last']:.4g}; "
                    + (f"stopped early after {done} of {n_updates}" if summary["stopped_early"] else f"ran all {done}")
                    + (", best critics restored" if restored else ""),
                    file=sys.stdout,
                )
        return stats

    # ------------------------------------------------------------------------------------ learning

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        callbacks: list[BaseCallback] = []
        if isinstance(callback, list):
            callbacks.extend(callback)
        elif isinstance(callback, BaseCallback):
            callbacks.append(callback)
        elif callback is not None:
            callbacks.append(ConvertCallback(callback))
        if not any(isinstance(c, StabilizationCallback) for c in callbacks):
            callbacks.append(StabilizationCallback(progress_bar=progress_bar))
        return super()._init_callback(callbacks, progress_bar)

    def learn(
        self: SelfSPEQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SPEQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSPEQ:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if reset_num_timesteps:  # a new run: phases due in the previous one are not carried over
            self.pending_stabilization_phases = 0
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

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

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        if self.env is not None:
            self._check_schedule(self.env)

    def _setup_model(self) -> None:
        super()._setup_model()
        # here rather than in __init__: SPEQ.load() restores the saved F and train_freq before this
        if self.env is not None:
            self._check_schedule(self.env)
        self._actor_params = [p for group in self.actor.optimizer.param_groups for p in group["params"]]
        if type(self.ent_coef_optimizer) is th.optim.Adam and self.log_ent_coef is not None:
            # SB3's Adam for log(alpha), as one fused kernel (same update rule)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)

    def _excluded_save_params(self) -> list[str]:
        # parameter lists are rebuilt from the policy, never saved
        excluded = ["_warned_fallback", "_actor_params"]
        return [*super()._excluded_save_params(), *excluded]


__all__ = ["SPEQ", "NonFiniteLossError"]
