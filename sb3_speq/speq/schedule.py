"""When a stabilization phase runs (paper, Algorithm 1: ``if m mod F = 0 then G <- N``)."""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ


class StabilizationCallback(BaseCallback):
    """
    Runs ``model.stabilize(model.stabilization_steps)`` each time ``num_timesteps`` crosses a
    multiple ``k F`` of ``model.stabilization_freq`` (the paper's F) with ``k F >= learning_starts``.
    Every multiple crossed counts, so one step of many envs that crosses two runs two phases.

    The crossing is noticed in ``on_step``, which SB3 calls before the step's transition is stored;
    the phase itself runs at the end of the rollout, after the transition is in the buffer and before
    the online update, which is the order of the authors' code (store, stabilize, update). The schedule
    is a function of ``num_timesteps`` alone, so it continues across ``save``/``load`` and
    ``learn(..., reset_num_timesteps=False)`` and is correct for ``n_envs > 1``. Phases due but not
    run yet are counted in ``model.pending_stabilization_phases``, which is saved with the model: when
    a callback stops training at a phase boundary (SB3 then skips the end of the rollout), the phase
    runs at the start of the next ``learn(..., reset_num_timesteps=False)``.

    ``SPEQ.learn`` adds this callback itself unless ``callback`` already holds one, so pass an
    instance (a subclass overriding :meth:`on_phase_end`, say) to act after each phase.

    :param progress_bar: show a progress bar for the updates of each phase
    :param verbose: verbosity level (the model's verbosity also prints one line per phase)
    """

    model: SPEQ

    def __init__(self, progress_bar: bool = False, verbose: int = 0):
        super().__init__(verbose)
        self.progress_bar = progress_bar
        self._last_boundary = 0

    def _on_training_start(self) -> None:
        freq = self.model.stabilization_freq
        self._last_boundary = self.model.num_timesteps // freq if freq > 0 else 0
        # a phase that a callback stopped training before (SB3 then skips the rollout's end) runs now,
        # on the buffer it would have run on: the count is saved with the model
        if self.model.pending_stabilization_phases > 0:
            buffer = self.model.replay_buffer
            if buffer is None or buffer.size() == 0:
                warnings.warn(
                    f"SPEQ: {self.model.pending_stabilization_phases} pending stabilization phase(s) dropped: the "
                    "replay buffer is empty (load it with load_replay_buffer() before learn() to run them)"
                )
                self.model.pending_stabilization_phases = 0
            self._run_pending()

    def _on_step(self) -> bool:
        freq = self.model.stabilization_freq
        boundary = self.model.num_timesteps // freq if freq > 0 else 0
        if boundary > self._last_boundary and self.model.stabilization_steps > 0:
            # every multiple of F crossed counts, however many one step of n_envs crossed
            first = max(self._last_boundary + 1, -(-self.model.learning_starts // freq))
            self.model.pending_stabilization_phases += max(boundary - first + 1, 0)
        self._last_boundary = max(boundary, self._last_boundary)
        return True

    def _on_rollout_end(self) -> None:
        self._run_pending()

    def _run_pending(self) -> None:
        while self.model.pending_stabilization_phases > 0:
            stats = self.model.stabilize(self.model.stabilization_steps, progress_bar=self.progress_bar)
            self.model.pending_stabilization_phases -= 1
            self.on_phase_end(stats)

    def on_phase_end(self, stats: dict[str, float]) -> None:
        """
        Called right after each phase, before the online update of that env step; override it to
        evaluate, log or checkpoint the model as the phase left it.

        :param stats: what :meth:`SPEQ.stabilize` returned
        """
