"""When a stabilization phase runs (paper, Algorithm 1: ``if m mod F = 0 then G <- N``)."""

from __future__ import annotations

from dataclasses import dataclass

from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

#: the paper's settings shared by every environment (Appendix A): random steps, F and N
LEARNING_STARTS = 5_000
STABILIZATION_FREQ = 10_000
STABILIZATION_STEPS = 75_000


def phases_due(num_timesteps: int, freq: int, learning_starts: int, n_updates: int = 1) -> int:
    """
    The phases due after ``num_timesteps`` env steps (summed over envs): one per multiple ``k F`` of ``freq``
    with ``learning_starts <= k F <= num_timesteps``, none when F or N is 0.
    """
    if freq <= 0 or n_updates <= 0 or num_timesteps < max(learning_starts, freq):
        return 0
    first = max(-(-learning_starts // freq), 1)
    return max(num_timesteps // freq - first + 1, 0)


def check_rollout(freq: int, train_freq: TrainFreq, n_envs: int) -> None:
    """Phases run at rollout ends, so a rollout must not cross a multiple of F twice (or run late and in pairs)."""
    if train_freq.unit != TrainFrequencyUnit.STEP:
        raise ValueError(
            f"train_freq must count steps when phases run (stabilization_freq={freq}): an episode can cross "
            f"several multiples of F, got train_freq={tuple(train_freq)}"
        )
    if freq < train_freq.frequency * n_envs:
        raise ValueError(
            f"stabilization_freq must be >= train_freq steps x n_envs ({train_freq.frequency} x {n_envs}), got {freq}"
        )


@dataclass
class PhaseSchedule:
    """
    The schedule of one run, saved with the model so that a checkpoint resumes exactly. A phase is due at
    each multiple of F from ``learning_starts`` on; one that is owed when the settings change or a new run
    starts (a checkpoint taken at a boundary, before its phase) stays owed and runs first.

    :param freq: the paper's F (0: no phases)
    :param learning_starts: no phase before this timestep
    :param n_updates: the paper's N (0: no phases)
    :param ran: the phases the schedule ran in this run (``stabilize()`` by hand does not count)
    :param offset: phases owed besides those due on the grid of F (carried over, or dropped when negative)
    """

    freq: int
    learning_starts: int
    n_updates: int
    ran: int = 0
    offset: int = 0

    def owed(self, num_timesteps: int) -> int:
        """The phases owed at ``num_timesteps`` and not run."""
        return max(self._due(num_timesteps) + self.offset - self.ran, 0)

    def _due(self, num_timesteps: int) -> int:
        return phases_due(num_timesteps, self.freq, self.learning_starts, self.n_updates)

    def drop(self, num_timesteps: int) -> None:
        """Forget the phases owed now (they cannot run: the replay buffer is empty)."""
        self.offset -= self.owed(num_timesteps)

    def reschedule(self, freq: int, learning_starts: int, n_updates: int, num_timesteps: int) -> None:
        """New F, ``learning_starts`` or N (load overrides): what is owed stays owed, unless phases are now off."""
        if (freq, learning_starts, n_updates) == (self.freq, self.learning_starts, self.n_updates):
            return
        owed = self.owed(num_timesteps)
        self.freq = freq
        self.learning_starts = learning_starts
        self.n_updates = n_updates
        if freq <= 0 or n_updates <= 0:
            owed = 0
        self.offset = owed + self.ran - self._due(num_timesteps)

    def restart(self, num_timesteps: int) -> None:
        """A new run from timestep 0 (``learn(reset_num_timesteps=True)``): what was owed at ``num_timesteps`` runs first."""
        self.offset = self.owed(num_timesteps)
        self.ran = 0
