"""The figures of ``report``: curves per system, and each env's overview with its phases."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from harness.anchors import DRAWN, draw_bands
from harness.records import AXIS_LABELS, load_phases, system_rank


def curves(
    plt: Any, source: list[dict], x_key: str, selected: list[str], title: str, path: Path, x_label: str, budget: bool
) -> None:
    """
    One panel per env of ``source``'s runs of the ``selected`` systems: return against ``x_key``, the mean over
    seeds with a min-to-max band; ``budget``: one gradient budget, so a linear gradient axis.
    """
    import matplotlib.ticker

    panels = sorted({r["env"] for r in source if r["system"] in selected})
    if not panels:
        return
    scales = sorted({r["scale"] for r in source})
    fig, axes = plt.subplots(1, len(panels), figsize=(max(6.5, 4.5 * len(panels)), 3.8), squeeze=False)
    for ax, e in zip(axes[0], panels):
        for s in selected:
            seeds = sorted({r["seed"] for r in source if r["system"] == s and r["env"] == e})
            runs = [[r for r in source if r["system"] == s and r["env"] == e and r["seed"] == seed] for seed in seeds]
            runs = [sorted(run, key=lambda r: r["env_steps"]) for run in runs if run]
            if not runs:
                continue
            n = min(len(run) for run in runs)
            x = np.mean([[r[x_key] for r in run[:n]] for run in runs], axis=0)
            y = np.array([[r["mean_return"] for r in run[:n]] for run in runs])
            keep = x > 0 if x_key == "gradient_steps" else np.isfinite(x)  # log axis
            color = f"C{selected.index(s)}"  # one colour per system across panels
            label = f"{s} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
            ax.plot(x[keep], y.mean(0)[keep], label=label, color=color)
            ax.fill_between(x[keep], y.min(0)[keep], y.max(0)[keep], alpha=0.2, color=color)
        ax.set_title(e)
        ax.set_xlabel(x_label)
        ax.set_ylabel(AXIS_LABELS["mean_return"])
        if x_key == "gradient_steps" and not budget:  # at one budget the linear axis reads better
            log_x(ax)
        elif x_key != "minutes":
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k"))
    for ax in axes[0]:
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(f"{title}\nscale {', '.join(map(str, scales))}; line: mean over seeds, band: min to max", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def _label(system: str, budget_of: str) -> str:
    return f"{system} (stopped at {budget_of}'s gradient budget)" if budget_of else system


def overview(rows: list[dict], out: Path, plt, minutes_label: str, anchors: list[dict] | None = None) -> None:  # type: ignore[no-untyped-def]
    """
    One figure per environment: score against env steps, gradient steps and minutes for every system,
    budget-limited runs included, mean over seeds with a +-1 sample std band (with ``anchors``, the archive's
    curves on the env-steps panel, dashed); and, where SPEQ runs wrote per-phase CSVs, the Q-bias and the
    return right before and after each phase.
    """
    figures = out / "figures"
    x_keys = ("env_steps", "gradient_steps", "minutes")
    for env in sorted({r["env"] for r in rows}):
        groups: dict[tuple[str, str], dict[int, list[dict]]] = {}
        for r in rows:
            if r["env"] == env:
                groups.setdefault((r["system"], r["budget_of"]), {}).setdefault(r["seed"], []).append(r)
        order = sorted(groups, key=lambda k: (system_rank(k[0]), k[1]))
        fig, axes = plt.subplots(1, len(x_keys), figsize=(15, 4.6))
        for i, key in enumerate(order):
            runs = [sorted(run, key=lambda r: (r["env_steps"], r["gradient_steps"])) for run in groups[key].values()]
            n = min(len(run) for run in runs)
            y = np.array([[r["mean_return"] for r in run[:n]] for run in runs])
            seeds = sorted(groups[key])
            label = f"{_label(*key)}, seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"
            for ax, x_key in zip(axes, x_keys):
                x = np.mean([[r[x_key] for r in run[:n]] for run in runs], axis=0)
                keep = x > 0 if x_key == "gradient_steps" else np.isfinite(x)  # log axis
                mean = y.mean(0)[keep]
                ax.plot(x[keep], mean, color=f"C{i}", label=label if x_key == "env_steps" else None)
                if len(runs) > 1:
                    std = y.std(0, ddof=1)[keep]
                    ax.fill_between(x[keep], mean - std, mean + std, color=f"C{i}", alpha=0.2)
        if anchors is not None:
            draw_bands(axes[0], anchors, env, max(r["env_steps"] for r in rows if r["env"] == env))
        for ax, x_key in zip(axes, x_keys):
            ax.set_xlabel(minutes_label if x_key == "minutes" else AXIS_LABELS[x_key])
            ax.set_ylabel(AXIS_LABELS["mean_return"])
            ax.grid(alpha=0.3)
        log_x(axes[1])
        # below the panels, so that no point (Ant's 5k one, say) is hidden
        entries = len(order) + (len(DRAWN) if anchors is not None else 0)
        fig.legend(loc="lower center", ncol=min(entries, 3), fontsize=8, frameon=False)
        scale = sorted({r["scale"] for r in rows if r["env"] == env})
        several = any(len(seeds) > 1 for seeds in groups.values())
        bands = "line: mean over seeds, band: +-1 sample std" if several else "one seed each, no band"
        fig.suptitle(f"{env}, scale {', '.join(map(str, scale))}: {bands}")
        fig.tight_layout(rect=(0, 0.06 + 0.03 * ((entries - 1) // 3), 1, 1))
        fig.savefig(figures / f"overview_{env}.png", dpi=110)
        plt.close(fig)
        print(f"wrote {figures / f'overview_{env}.png'}")

    by_env: dict[tuple[str, str], list[list[dict]]] = {}
    for (system, env, seed), phase_rows in load_phases(out).items():
        run = sorted(
            (r for r in rows if (r["system"], r["env"], str(r["seed"])) == (system, env, seed)),
            key=lambda r: (r["env_steps"], r["gradient_steps"]),
        )
        for p in phase_rows:  # the actor is frozen in a phase: its effect shows in the evaluation after
            later = [r for r in run if r["env_steps"] > p["env_steps"]]
            p["return_next"] = later[0]["mean_return"] if later else float("nan")
            p["next_steps"] = later[0]["env_steps"] - p["env_steps"] if later else float("nan")
        if phase_rows:
            by_env.setdefault((env, system), []).append(phase_rows)
    for (env, system), runs in by_env.items():
        n = min(len(run) for run in runs)
        steps = np.array([r["env_steps"] for r in runs[0][:n]])
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for when, label, color in (("before", "before the phase", "C0"), ("after", "right after the phase", "C1")):
            bias = np.array([[r[f"q_bias_{when}"] for r in run[:n]] for run in runs])
            axes[0].errorbar(steps, bias.mean(0), yerr=std_or_none(bias), marker="o", capsize=3, color=color, label=label)
        gaps = np.array([[r["next_steps"] for r in run[:n]] for run in runs], dtype=float)
        after = f"{int(np.nanmax(gaps)):,} env steps after the phase" if np.isfinite(gaps).any() else "after the phase"
        for field, label, color in (
            ("return_before", "at the phase (the actor is frozen in it)", "C0"),
            ("return_next", after, "C2"),
        ):
            ret = np.array([[r[field] for r in run[:n]] for run in runs])
            axes[1].errorbar(steps, ret.mean(0), yerr=std_or_none(ret), marker="o", capsize=3, color=color, label=label)
        mc = np.array([[r["mc_return"] for r in run[:n]] for run in runs])
        axes[0].axhline(0.0, color="grey", lw=0.8)
        axes[0].set_ylabel("Q-bias: mean Q(s, a) - discounted MC return")
        axes[0].set_title(
            f"critics on the buffer's last 10 episodes (MC return {np.nanmean(mc[:, -1]):.0f} at the end)", fontsize=9
        )
        axes[1].set_ylabel(AXIS_LABELS["mean_return"])
        for ax in axes:
            ax.set_xlabel("env steps (phase at this step)")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        bars = f"mean over {len(runs)} seeds, bars +-1 sample std" if len(runs) > 1 else "one seed, no bars"
        fig.suptitle(f"{system} phases on {env}: {bars}")
        fig.tight_layout()
        name = f"phases_{env}.png" if system == "speq" else f"phases_{env}__{system}.png"
        fig.savefig(figures / name, dpi=110)
        plt.close(fig)
        print(f"wrote {figures / name}")


def summary_figure(rows: list[dict], path: Path, plt: Any, minutes_label: str, anchors: list[dict] | None = None) -> None:
    """
    The results page's one figure: per env (columns), score against env steps (top) and against minutes (bottom)
    for every system, the mean over seeds with a +-1 sample std band (with ``anchors``, the archive's curves on
    the env-steps row, dashed).
    """
    envs = sorted({r["env"] for r in rows})
    systems = sorted({r["system"] for r in rows}, key=system_rank)
    fig, axes = plt.subplots(2, len(envs), figsize=(4.2 * len(envs), 6.6), squeeze=False)
    for col, env in enumerate(envs):
        for i, system in enumerate(systems):
            seeds = sorted({r["seed"] for r in rows if (r["system"], r["env"]) == (system, env)})
            runs = [
                sorted(
                    (r for r in rows if (r["system"], r["env"], r["seed"]) == (system, env, seed)),
                    key=lambda r: (r["env_steps"], r["gradient_steps"]),
                )
                for seed in seeds
            ]
            if not runs:
                continue
            n = min(len(run) for run in runs)
            y = np.array([[r["mean_return"] for r in run[:n]] for run in runs])
            for row, x_key in enumerate(("env_steps", "minutes")):
                ax = axes[row][col]
                x = np.mean([[r[x_key] for r in run[:n]] for run in runs], axis=0)
                ax.plot(x, y.mean(0), color=f"C{i}", label=system if row == 0 else None)
                if len(runs) > 1:
                    std = y.std(0, ddof=1)
                    ax.fill_between(x, y.mean(0) - std, y.mean(0) + std, color=f"C{i}", alpha=0.15)
        if anchors is not None:
            draw_bands(axes[0][col], anchors, env, max(r["env_steps"] for r in rows if r["env"] == env))
        axes[0][col].set_title(f"{env}\n{seeds_line(rows, env)}", fontsize=9)
        axes[0][col].set_xlabel(AXIS_LABELS["env_steps"])
        axes[1][col].set_xlabel(minutes_label)
        for row in (0, 1):
            axes[row][col].set_ylabel(AXIS_LABELS["mean_return"])
            axes[row][col].grid(alpha=0.3)
    # one legend for every panel: a system keeps its colour, and the archive's curves are named once
    legend: dict[str, Any] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(re.sub(r", \w+-v4,", ", Gym v4,", label), handle)
    fig.suptitle("score against env steps (top) and minutes (bottom); line: mean over seeds, band: +-1 sample std")
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.04 + 0.025 * ((len(legend) - 1) // 4), 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def seeds_line(rows: list[dict], env: str) -> str:
    """The seeds of each system on ``env``, in one line (systems with the same seeds named together)."""
    by_seeds: dict[str, list[str]] = {}
    for system in sorted({r["system"] for r in rows if r["env"] == env}, key=system_rank):
        seeds = sorted({r["seed"] for r in rows if (r["system"], r["env"]) == (system, env)})
        by_seeds.setdefault(", ".join(map(str, seeds)), []).append(system)
    return "; ".join(f"{' '.join(systems)}: seed{'s' if ',' in seeds else ''} {seeds}" for seeds, systems in by_seeds.items())


def log_x(ax: Any) -> None:
    """A log x axis, where a line has a point above 0 (runs that made no update yet have none: the axis stays linear)."""
    if any(np.size(line.get_xdata()) and np.max(line.get_xdata()) > 0 for line in ax.lines):
        ax.set_xscale("log")


def std_or_none(values: np.ndarray) -> np.ndarray | None:
    """Error bars over seeds (rows): the sample std, none for one seed."""
    return values.std(0, ddof=1) if len(values) > 1 else None
