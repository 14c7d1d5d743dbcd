"""
Offline stabilization phases on an SB3 off-policy algorithm: the schedule saved with the model, ``stabilize()``,
the counters of Table 1 and the callbacks told about each phase. ``SPEQ`` is ``(OfflineStabilization, SAC)``.
"""

from __future__ import annotations

import warnings
from typing import Any, TypeVar, cast

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_speq.common import schedule
from sb3_speq.common.callbacks import StabilizationCallback, phase_listeners
from sb3_speq.common.checks import NonFiniteLoss, NonFiniteLossError, check_number
from sb3_speq.common.phase import Phase, PhaseModel, PhaseSettings, PhaseStats

SelfStabilized = TypeVar("SelfStabilized", bound="OfflineStabilization")

#: the counters logged under ``speq/`` after each rollout and phase
COUNTERS = (
    "total_gradient_steps",
    "n_stabilization_phases",
    "critic_updates_online",
    "critic_updates_stabilization",
    "actor_updates",
)


class OfflineStabilization(OffPolicyAlgorithm):
    """
    A phase of ``stabilization_steps`` (N) updates every ``stabilization_freq`` (F) env steps, for the off-policy
    algorithm listed after this class in a subclass's bases. That algorithm calls :meth:`_init_stabilization`
    before SB3's constructor and provides :meth:`phase_settings` and what a
    :class:`~sb3_speq.common.phase.PhaseModel` reads; its phases take :func:`~sb3_speq.common.phase.reference_update`
    unless it gives a faster update (:meth:`phase_paths`).
    """

    policy: Any
    #: when the phases run; saved with the model
    phase_schedule: schedule.PhaseSchedule
    #: the StabilizationCallbacks of the current learn(), told about each phase
    _phase_listeners: list[StabilizationCallback]
    _warned_fallback: bool
    log_ent_coef: th.Tensor | None
    ent_coef_tensor: th.Tensor

    def _init_stabilization(self, freq: int, n_updates: int, updates: str) -> None:
        """F, N and what a phase updates, and Table 1's counters at zero: before SB3's constructor, which may learn."""
        self.stabilization_freq = freq
        self.stabilization_steps = n_updates
        self.stabilization_updates = updates
        self.n_stabilization_phases = 0
        self.critic_updates_online = 0
        self.critic_updates_stabilization = 0
        self.actor_updates = 0

    def current_ent_coef(self) -> th.Tensor:
        """The entropy coefficient alpha as a detached tensor (frozen during phases)."""
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def phase_settings(self, n_updates: int) -> PhaseSettings:
        """The settings a phase of ``n_updates`` updates reads, as they stand now."""
        raise NotImplementedError

    def phase_paths(self, settings: PhaseSettings) -> dict[str, Any]:
        """
        The path a phase with ``settings`` takes: ``phase_path``, ``"reference"`` here (an algorithm with a faster
        update returns ``"fast"`` and gives the update as ``fast_update(settings, compile)``, a
        :class:`~sb3_speq.common.phase.FastUpdate`), ``phase_fallback`` (why not the fast one, when it was asked
        for) and ``phase_compile``.
        """
        fallback = None if settings.impl == "reference" else f"{type(self).__name__} has no fast phase update"
        return {"phase_path": "reference", "phase_fallback": fallback, "phase_compile": False}

    def _read_settings(self) -> None:
        """
        Check the settings as the constructor checks them, before SB3 builds the model and at each ``learn()``,
        which reads them again (an attribute set since is checked before any step): here F and N.
        """
        for name in ("stabilization_freq", "stabilization_steps"):
            check_number(name, getattr(self, name), 0, integer=True)

    @property
    def critic_updates(self) -> int:
        """Critic mini-batch updates so far, online and in phases (each updates every critic)."""
        return self.critic_updates_online + self.critic_updates_stabilization

    @property
    def total_gradient_steps(self) -> int:
        """Gradient steps as the paper's Table 1 counts them: ``n_critics`` per critic update, one per actor update."""
        return self.policy.critic.n_critics * self.critic_updates + self.actor_updates

    @property
    def n_scheduled_phases(self) -> int:
        """The phases the schedule ran in this run (``stabilize()`` by hand does not count)."""
        return self.phase_schedule.ran

    @property
    def pending_stabilization_phases(self) -> int:
        """Phases the schedule owes at ``num_timesteps`` and has not run (a checkpoint or a stop at a boundary)."""
        return self.phase_schedule.owed(self.num_timesteps)

    def _record_counters(self) -> None:
        self.logger.record("train/total_gradient_steps", self.total_gradient_steps)
        for key in COUNTERS:
            self.logger.record(f"speq/{key}", getattr(self, key))

    def _schedule_settings(self) -> tuple[int, int, int]:
        return self.stabilization_freq, self.learning_starts, self.stabilization_steps

    def _check_schedule(self, env: VecEnv) -> None:
        if self.stabilization_freq and self.stabilization_steps:
            schedule.check_rollout(self.stabilization_freq, self.train_freq, env.num_envs)  # type: ignore[arg-type]

    def stabilize(self, n_updates: int, progress_bar: bool = False) -> PhaseStats:
        """
        One offline stabilization phase: ``n_updates`` critic updates on the replay buffer as it stands,
        actor and alpha frozen, targets Polyak-updated after each, the critics' optimizer shared with
        online training. A phase run by hand counts in ``n_stabilization_phases``, not in the schedule.

        :param n_updates: number of critic updates (the paper's N)
        :param progress_bar: show a progress bar over the updates
        :return: what the phase did, logged as ``speq/phase_*`` (listed in docs/speq.md)
        """
        check_number("n_updates", n_updates, 0, integer=True)
        if self.replay_buffer is None or self.replay_buffer.size() == 0:
            raise RuntimeError("stabilize() needs a non-empty replay buffer: collect transitions first")
        if getattr(self, "_logger", None) is None:
            # a model loaded (or built) without learn(): SB3 configures the logger in learn()
            self.set_logger(configure_logger(self.verbose, self.tensorboard_log, type(self).__name__))
        if n_updates == 0:  # nothing to do is not a phase
            return PhaseStats.empty()
        phase = Phase(cast(PhaseModel, self), self.phase_settings(n_updates), self.n_stabilization_phases + 1, progress_bar)
        if phase.fallback is not None and self.verbose >= 1 and not self._warned_fallback:
            print(f"SPEQ: stabilization uses the reference path ({phase.fallback})")
            self._warned_fallback = True
        try:
            stats = phase.run()
        except NonFiniteLoss as error:
            raise NonFiniteLossError(f"{error} in stabilization phase {phase.number}; training stopped") from None
        finally:  # what was applied counts, even on an error or Ctrl-C: the phase's updates, of the kinds it makes
            if self.stabilization_updates != "actor":
                self.critic_updates_stabilization += phase.applied
            if self.stabilization_updates != "critic":
                self.actor_updates += phase.applied
        self.n_stabilization_phases += 1
        stats.record(self.logger)
        self._record_counters()
        if self.verbose >= 1:
            print(stats.describe(phase.number, self.num_timesteps, n_updates))
        return stats

    def _run_scheduled_phases(self) -> None:
        """Run the phases due at ``num_timesteps``; tell each :class:`StabilizationCallback` of ``learn()``."""
        owed = self.phase_schedule.owed
        while owed(self.num_timesteps) > 0:
            if self.replay_buffer is None or self.replay_buffer.size() == 0:
                warnings.warn(
                    f"SPEQ: {owed(self.num_timesteps)} pending stabilization phase(s) dropped: the replay "
                    "buffer is empty (load it with load_replay_buffer() before learn() to run them)"
                )
                self.phase_schedule.drop(self.num_timesteps)
                return
            stats = self.stabilize(self.stabilization_steps, progress_bar=self._phase_progress_bar)
            self.phase_schedule.ran += 1
            for listener in self._phase_listeners:
                listener.on_phase_end(stats)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        callback = super()._init_callback(callback, progress_bar)
        # the model runs the schedule; every StabilizationCallback in the tree hears about each phase, once
        self._phase_listeners = phase_listeners(callback)
        self._phase_progress_bar = progress_bar or any(c.progress_bar for c in self._phase_listeners)
        return callback

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> Any:
        # phases owed from before this rollout (a checkpoint), then those of its steps, before the update
        self._run_scheduled_phases()
        rollout = super().collect_rollouts(*args, **kwargs)
        if rollout.continue_training:
            self._run_scheduled_phases()
        return rollout

    def learn(
        self: SelfStabilized,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStabilized:
        self._read_settings()
        # F, learning_starts and N count from now, as set; a new run counts from step 0 (as SB3 is about to), and
        # a phase owed when the last run stopped (a checkpoint at a boundary, RL Zoo's -i) runs first
        if self.env is not None:
            self._check_schedule(self.env)
        self.phase_schedule.reschedule(*self._schedule_settings(), self.num_timesteps)
        if reset_num_timesteps:
            self.phase_schedule.restart(self.num_timesteps)
            self.num_timesteps = 0
        name = tb_log_name or type(self).__name__
        return super().learn(total_timesteps, callback, log_interval, name, reset_num_timesteps, progress_bar)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        if self.env is not None:
            self._check_schedule(self.env)

    def _setup_model(self) -> None:
        # here rather than in __init__: load() sets the saved attributes and its overrides before this
        self._read_settings()
        settings = self._schedule_settings()
        if getattr(self, "phase_schedule", None) is None:  # a schedule made now owes nothing for past steps
            self.phase_schedule = schedule.PhaseSchedule(*settings, ran=schedule.phases_due(self.num_timesteps, *settings))
        else:  # a loaded model: its overrides keep the phases it owes
            self.phase_schedule.reschedule(*settings, self.num_timesteps)
        super()._setup_model()
        if self.env is not None:
            self._check_schedule(self.env)
        self._phase_listeners = []
        self._phase_progress_bar = False
        self._warned_fallback = False

    def _excluded_save_params(self) -> list[str]:
        # rebuilt by each learn(), never saved
        return [*super()._excluded_save_params(), "_warned_fallback", "_phase_listeners", "_phase_progress_bar"]
