"""When a stabilization phase runs (paper, Algorithm 1: ``if m mod F = 0 then G <- N``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ


class StabilizationCallback(BaseCallback):
    """
    Runs ``model.stabilize(model.stabilization_steps)`` each time ``num_timesteps`` crosses a
    multiple of ``model.stabilization_freq`` (the paper's F), once ``learning_starts`` is reached.

    The crossing is noticed in ``on_step``, which SB3 calls before the step's transition is stored;
    the phase itself runs at the end of the rollout, after the transition is in the buffer and before
    the online update, which is the order of the authors' code (store, stabilize, update). The schedule
    is a function of ``num_timesteps`` alone, so it continues across ``save``/``load`` and
    ``learn(..., reset_num_timesteps=False)`` and is correct for ``n_envs > 1``.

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
        self._pending = 0

    def _on_training_start(self) -> None:
        freq = self.model.stabilization_freq
        self._last_boundary = self.model.num_timesteps // freq if freq > 0 else 0
        self._pending = 0

    def _on_step(self) -> bool:
        freq = self.model.stabilization_freq
        if freq > 0 and self.model.stabilization_steps > 0:
            boundary = self.model.num_timesteps // freq
            if boundary > self._last_boundary:
                self._last_boundary = boundary
                if self.model.num_timesteps >= self.model.learning_starts:
                    self._pending += 1
        return True

    def _on_rollout_end(self) -> None:
        while self._pending > 0:
            self._pending -= 1
            stats = self.model.stabilize(self.model.stabilization_steps, progress_bar=self.progress_bar)
            self.on_phase_end(stats)

    def on_phase_end(self, stats: dict[str, float]) -> None:
        """
        Called right after each phase, before the online update of that env step; override it to
        evaluate, log or checkpoint the model as the phase left it.

        :param stats: what :meth:`SPEQ.stabilize` returned
        """
