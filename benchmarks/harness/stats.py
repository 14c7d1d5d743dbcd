"""The statistics of the tables: the score rule, the IQM, the bootstrap intervals, the sample std."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (Agarwal et al., 2021)."""
    values = np.sort(values)
    n = len(values)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(values[lo:hi].mean()) if hi > lo else float(values.mean())


def bootstrap_ci(
    groups: list[np.ndarray], statistic: Callable[[np.ndarray], float], n_boot: int = 2_000, seed: int = 0
) -> tuple[float, float]:
    """
    95% percentile bootstrap interval of ``statistic`` over runs, stratified: each resample draws every
    group's runs (an env's seeds) from that group alone, so that each env keeps its number of runs.
    """
    rng = np.random.default_rng(seed)
    stats = [statistic(np.concatenate([rng.choice(g, size=len(g), replace=True) for g in groups])) for _ in range(n_boot)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def difference_ci(a: np.ndarray, b: np.ndarray, n_boot: int = 2_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of ``mean(a) - mean(b)``, each side's runs resampled on their own."""
    rng = np.random.default_rng(seed)
    stats = [rng.choice(a, size=len(a)).mean() - rng.choice(b, size=len(b)).mean() for _ in range(n_boot)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def welch_ci(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """
    Welch's 95% t interval for ``mean(a) - mean(b)`` (unequal variances, Welch-Satterthwaite degrees of freedom):
    with three seeds a side it is wide where the percentile bootstrap, which under-covers there, is narrow.
    """
    from scipy import stats

    if np.var(a) == 0.0 and np.var(b) == 0.0:  # no spread on either side: the difference itself
        return float(np.mean(a) - np.mean(b)), float(np.mean(a) - np.mean(b))
    interval = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    return float(interval.low), float(interval.high)


def sample_std(values: Any) -> float:
    """The sample standard deviation (ddof = 1) of every +- here; nan for fewer than two values."""
    values = np.asarray(values, dtype=float)
    return float(values.std(ddof=1)) if len(values) > 1 else float("nan")


def mean_std(values: Any, digits: int = 1) -> str:
    """``mean +- sample std``, or the value alone for one run."""
    if len(values) == 1:
        return f"{values[0]:,.{digits}f}"
    return f"{np.mean(values):,.{digits}f} +- {sample_std(values):,.{digits}f}"


def final_rows(rows: list[dict]) -> dict[tuple[str, str, int], dict]:
    """
    :data:`SCORE_RULE`: per run, its last row (the final model), with ``end_mean``, the mean over every
    evaluation at the run's last env step, and ``end_evals``, how many there were.
    """
    final: dict[tuple[str, str, int], dict] = {}
    for r in rows:
        key = (r["system"], r["env"], r["seed"])
        if key not in final or r["env_steps"] >= final[key]["env_steps"]:  # the last row of a run wins
            final[key] = r
    for key, last in final.items():
        at_end = [
            r["mean_return"] for r in rows if (r["system"], r["env"], r["seed"]) == key and r["env_steps"] == last["env_steps"]
        ]
        final[key] = {**last, "end_mean": float(np.mean(at_end)), "end_evals": len(at_end)}
    return final


def interval_cells(x: np.ndarray, y: np.ndarray, a: str, b: str) -> str:
    """``mean(x) - mean(y)`` with its 95% bootstrap and Welch intervals, as table cells (none over one seed)."""
    single = [s for s, values in ((a, x), (b, y)) if len(values) < 2]
    if single:  # an interval over one run would hide that side's spread
        none = f"none: one seed of {' and '.join(single)}"
        return f"{x.mean() - y.mean():,.1f} | {none} | {none}"
    boot, welch = difference_ci(x, y), welch_ci(x, y)
    return f"{x.mean() - y.mean():,.1f} | [{boot[0]:,.1f}, {boot[1]:,.1f}] | [{welch[0]:,.1f}, {welch[1]:,.1f}]"
