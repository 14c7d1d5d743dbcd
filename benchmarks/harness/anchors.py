"""
Published learning curves of other code (``benchmarks/anchors/``: the SimbaV2 authors' archive of SAC, DroQ
and CrossQ on Gym v4, 10 seeds each) as reference bands and a reference table beside this package's runs.
They are Gym v4 runs of other implementations, not this package's: a check of the harness (this package's SAC
against the archive's SAC) and a rough scale for the others, never a result of this package.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

#: the archive's systems drawn beside the runs, with their labels
DRAWN = {"sac": "SAC", "droq_utd20": "DroQ (UTD 20)", "crossq": "CrossQ (width 2048)"}
#: each seed's evaluations within this many env steps of a point are averaged (the anchors' README)
WINDOW = 10_000


def load_anchors(path: Path) -> list[dict[str, Any]]:
    """The archive's rows: ``system``, ``env`` (a Gym v4 id), ``seed``, ``env_step``, ``return``."""
    with path.open() as f:
        return [
            {
                "system": r["system"],
                "env": r["env"],
                "seed": int(r["seed"]),
                "step": int(r["env_step"]),
                "ret": float(r["return"]),
            }
            for r in csv.DictReader(f)
        ]


def archive_env(env_id: str) -> str:
    """The archive's env for one of this package's (``Hopper-v5`` -> ``Hopper-v4``)."""
    return env_id.rsplit("-v", 1)[0] + "-v4"


def seed_scores(anchors: list[dict[str, Any]], system: str, env_id: str, step: int) -> np.ndarray:
    """Per seed, the mean of its evaluations within :data:`WINDOW` env steps of ``step`` (seeds with none left out)."""
    env = archive_env(env_id)
    by_seed: dict[int, list[float]] = {}
    for r in anchors:
        if r["system"] == system and r["env"] == env and abs(r["step"] - step) <= WINDOW:
            by_seed.setdefault(r["seed"], []).append(r["ret"])
    return np.array([np.mean(v) for _, v in sorted(by_seed.items())])


def curve(anchors: list[dict[str, Any]], system: str, env_id: str, up_to: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The archive's mean and sample std over seeds on a grid of env steps to ``up_to`` (each seed interpolated)."""
    env = archive_env(env_id)
    runs: dict[int, list[tuple[int, float]]] = {}
    for r in anchors:
        if r["system"] == system and r["env"] == env:
            runs.setdefault(r["seed"], []).append((r["step"], r["ret"]))
    if not runs:
        return np.array([]), np.array([]), np.array([])
    last = min(max(s for s, _ in run) for run in runs.values())
    grid = np.linspace(0, min(up_to, last), 101)
    points = [np.array(sorted(run), dtype=float) for run in runs.values()]
    values = np.array([np.interp(grid, run[:, 0], run[:, 1]) for run in points])
    return grid, values.mean(0), values.std(0, ddof=1) if len(values) > 1 else np.zeros_like(grid)


def draw_bands(ax: Any, anchors: list[dict[str, Any]], env_id: str, up_to: int) -> None:
    """The archive's curves on an env-steps axis: dashed mean, faint +-1 sample std band, labelled as other code."""
    for i, (system, label) in enumerate(DRAWN.items()):
        grid, mean, std = curve(anchors, system, env_id, up_to)
        if grid.size == 0:
            continue
        color = f"C{7 + i}"
        ax.plot(
            grid, mean, ls="--", lw=1.0, color=color, label=f"archive {label}, {archive_env(env_id)}, 10 seeds (other code)"
        )
        ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.08)


def anchor_table(anchors: list[dict[str, Any]], final: dict[tuple[str, str, int], dict], step: int) -> list[str]:
    """
    The archive's SAC, DroQ and CrossQ at ``step`` per env (mean +- sample std over its seeds) beside this
    package's SB3 SAC there (its runs' scores): the harness check.
    """
    envs = sorted({k[1] for k in final})
    lines = [
        "",
        f"External anchors at {step:,} env steps: the SimbaV2 authors' archive (benchmarks/anchors/), Gym v4 runs of "
        "other code, not this package's; each seed's evaluations within +-10k env steps averaged, mean +- sample "
        "std over its seeds. This package's SB3 SAC (Gymnasium v5) beside the archive's SAC checks the harness:",
        "",
        "| env | archive env | " + " | ".join(f"archive {label}" for label in DRAWN.values()) + " | this package's SAC |",
        "|---|---|" + "---|" * (len(DRAWN) + 1),
    ]
    sac_systems = sorted({k[0] for k in final if k[0].split("+")[0] == "sac"}) or ["sac"]
    for env in envs:
        cells = []
        for system in DRAWN:
            scores = seed_scores(anchors, system, env, step)
            cells.append(f"{scores.mean():,.0f} +- {scores.std(ddof=1):,.0f} ({len(scores)})" if len(scores) > 1 else "-")
        for sac_system in sac_systems:  # SB3 SAC, and its variants (+nocfrc: Ant as Ant-v4 has it)
            sac = [r["mean_return"] for k, r in final.items() if k[:2] == (sac_system, env)]
            own = f"{mean_std(sac)} ({len(sac)})" if sac else "-"
            name = env if sac_system == "sac" else f"{env} ({sac_system})"
            lines.append(f"| {name} | {archive_env(env)} | {' | '.join(cells)} | {own} |")
    return lines


def mean_std(values: list[float]) -> str:
    """``mean +- sample std``, or the value alone for one run."""
    if len(values) == 1:
        return f"{values[0]:,.0f}"
    return f"{np.mean(values):,.0f} +- {np.std(values, ddof=1):,.0f}"
