"""When a stabilization phase runs (paper, Algorithm 1: ``if m mod F = 0 then G <- N``)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from sb3_speq.speq.speq import SPEQ


def phases_due(num_timesteps: int, freq: int, learning_starts: int, n_updates: int = 1) -> int:
    """
    The phases owed after ``num_timesteps`` env steps (summed over envs): one per multiple ``k F`` of ``freq``
    with ``learning_starts <= k F <= num_timesteps``, none when F or N is 0. Saved state only: a model resumes exactly.
    """
    if freq <= 0 or n_updates <= 0 or num_timesteps < max(learning_starts, freq):
        return 0
    first = max(-(-learning_starts // freq), 1)
    return max(num_timesteps // freq - first + 1, 0)


def find_callbacks(callback: BaseCallback | None) -> Iterator[BaseCallback]:
    """Every callback of the tree, depth first (``CallbackList``, ``EventCallback`` children, ``callback_on_new_best``)."""
    if callback is None:
        return
    yield callback
    for child in getattr(callback, "callbacks", None) or ():
        yield from find_callbacks(child)
    for name in ("callback", "callback_on_new_best"):
        child = getattr(callback, name, None)
        if isinstance(child, BaseCallback):
            yield from find_callbacks(child)


class StabilizationCallback(BaseCallback):
    """
    Hears about each stabilization phase that ``learn()`` runs (override :meth:`on_phase_end`), from anywhere
    in the callback tree; the model runs the schedule, after a step's transition is stored and before its update.

    :param progress_bar: show a progress bar over each phase's updates (as ``learn(progress_bar=True)`` does)
    :param verbose: verbosity level (the model's verbosity also prints one line per phase)
    """

    model: SPEQ

    def __init__(self, progress_bar: bool = False, verbose: int = 0):
        super().__init__(verbose)
        self.progress_bar = progress_bar

    def _on_step(self) -> bool:
        return True

    def on_phase_end(self, stats: dict[str, float]) -> None:
        """Called right after each phase, before that env step's online update, with what :meth:`SPEQ.stabilize` returned."""
