"""Callbacks that hear about the stabilization phases ``learn()`` runs."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from sb3_speq.common.phase import PhaseStats
    from sb3_speq.common.stabilization import OfflineStabilization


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
    in the callback tree, once per phase; the model runs the schedule, after a step's transition is stored
    and before its update.

    :param progress_bar: show a progress bar over each phase's updates (as ``learn(progress_bar=True)`` does)
    :param verbose: verbosity level (the model's verbosity also prints one line per phase)
    """

    model: OfflineStabilization

    def __init__(self, progress_bar: bool = False, verbose: int = 0):
        super().__init__(verbose)
        self.progress_bar = progress_bar

    def _on_step(self) -> bool:
        return True

    def on_phase_end(self, stats: PhaseStats) -> None:
        """Called right after each phase, before that env step's online update, with what :meth:`SPEQ.stabilize` returned."""


def phase_listeners(callback: BaseCallback) -> list[StabilizationCallback]:
    """Every :class:`StabilizationCallback` in the tree of ``callback``, each once."""
    found = [c for c in find_callbacks(callback) if isinstance(c, StabilizationCallback)]
    return list({id(c): c for c in found}.values())
