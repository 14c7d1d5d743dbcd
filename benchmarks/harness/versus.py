"""
``report``'s comparison with CrossQ: SAC, SPEQ, DroQ, sb3-contrib's CrossQ and SPEQ's phases on CrossQ's critics
at the runs' last env step and at equal minutes, with the differences of their mean scores and their intervals.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from harness.records import load_phases, system_rank
from harness.stats import interval_cells, mean_std
from harness.tables import unrecorded

#: the systems of the comparison, in the order of its table
SYSTEMS = ["sac", "speq", "droq", "crossq_small", "crossq", "speq_crossq"]
#: the differences it reports: (a, b, what a - b measures)
PAIRS = [
    ("speq", "crossq_small", "SPEQ against CrossQ at width 256"),
    ("speq", "crossq", "SPEQ against CrossQ at its default width"),
    ("speq_crossq", "crossq_small", "what the phases add to CrossQ's critics"),
    ("speq_crossq", "speq", "CrossQ's critics against SPEQ's, both with phases"),
]


def score_at(rows: list[dict], minutes: float) -> float:
    """
    A run's score once it has used ``minutes``: its last evaluation within them (its first if none is). ``rows``
    are the run's evaluations in the order they were made.
    """
    within = [r for r in rows if r["minutes"] <= minutes] or rows[:1]
    return float(within[-1]["mean_return"])


def versus_table(
    out: Path, rows: list[dict], final: dict[tuple[str, str, int], dict], minutes_label: str, measured: bool = True
) -> list[str]:
    """
    Where CrossQ ran: per env, each system's seeds, gradient steps, minutes and score at the last env step, the
    means over the envs where every system of the table ran, and the differences of :data:`PAIRS` at equal env
    steps and at equal minutes (the minutes of the faster system of the pair, each run's score its last
    evaluation within them). A tagged variant's systems (``crossq_small+nocfrc``, ...) among their own.

    :param out: the results folder (its runs' JSONs say which were made before the dropout-mask fix)
    :param measured: whether the rows' minutes are measured alike (``report --minutes``); the runs' own wall
        clocks, from shared cores and other machines, get no comparison at equal minutes
    """
    tags = sorted({k[0].partition("+")[2] for k in final})
    return [
        line for tag in tags for line in versus_variant(out, rows, final, minutes_label, f"+{tag}" if tag else "", measured)
    ]


def versus_variant(
    out: Path, rows: list[dict], final: dict[tuple[str, str, int], dict], minutes_label: str, suffix: str, measured: bool
) -> list[str]:
    """:func:`versus_table` for the systems named ``<system><suffix>``."""
    systems = [s + suffix for s in SYSTEMS if any(k[0] == s + suffix for k in final)]
    if not any(s.startswith(("crossq", "speq_crossq")) for s in systems):
        return []
    envs = sorted({k[1] for k in final if k[0] in systems})
    runs = {(s, e): [v for k, v in sorted(final.items()) if k[:2] == (s, e)] for s in systems for e in envs}
    variant = f", the variant {suffix[1:]}" if suffix else ""
    lines = [
        "",
        f"Against CrossQ at the last env step{variant} (score rule and +- as above; {minutes_label}; 'before the fix': "
        "runs made before the dropout-mask fix, which it changes, as the provenance table lists them):",
        "",
    ]
    lines += ["| env | system | seeds | gradient steps | minutes | score | before the fix |", "|---|---|---|---|---|---|---|"]
    for e in envs:
        for s in systems:
            if group := runs[(s, e)]:
                lines.append(
                    f"| {e} | {s} | {', '.join(str(v['seed']) for v in group)} | "
                    f"{np.mean([v['gradient_steps'] for v in group]):,.0f} | {np.mean([v['minutes'] for v in group]):,.1f} | "
                    f"{mean_std([v['mean_return'] for v in group])} | {before_fix(out, group)} |"
                )
    everywhere = [s for s in systems if all(runs[(s, e)] for e in envs)]
    if len(envs) > 1 and everywhere:
        for s in everywhere:
            grads, minutes, score = (
                np.mean([np.mean([v[key] for v in runs[(s, e)]]) for e in envs])
                for key in ("gradient_steps", "minutes", "mean_return")
            )
            lines.append(f"| mean of {len(envs)} envs | {s} | - | {grads:,.0f} | {minutes:,.1f} | {score:,.1f} | |")
    differences, at_minutes = [], []
    for e in envs:
        for a, b, what in ((a + suffix, b + suffix, what) for a, b, what in PAIRS):
            if not (runs.get((a, e)) and runs.get((b, e))):
                continue
            x, y = (np.array([v["mean_return"] for v in runs[(s, e)]]) for s in (a, b))
            differences.append(f"| {e} | {what}: {a} - {b} | {interval_cells(x, y, a, b)} |")
            budget = min(np.mean([v["minutes"] for v in runs[(s, e)]]) for s in (a, b))
            if not (measured and np.isfinite(budget)):
                continue
            per_run = {s: np.array([score_at(curve(rows, v), budget) for v in runs[(s, e)]]) for s in (a, b)}
            at_minutes.append(
                f"| {e} | {a} - {b} | {budget:,.1f} | {per_run[a].mean():,.1f} | {per_run[b].mean():,.1f} | "
                f"{interval_cells(per_run[a], per_run[b], a, b)} |"
            )
    header = "| env | difference | mean | 95% bootstrap interval | 95% Welch t interval |"
    if differences:
        lines += ["", "The differences at the last env step (interval rules as above):", "", header, "|---|---|---|---|---|"]
        lines += differences
    if differences and not measured:
        lines += [
            "",
            "No comparison at equal minutes: these minutes are the runs' own wall clocks (shared cores, other machines).",
        ]
    if at_minutes:
        lines += [
            "",
            "The same pairs at equal minutes: each run's last evaluation within the minutes the faster system of the "
            "pair takes to the last env step (its mean over seeds):",
            "",
            "| env | difference | minutes | score of a | score of b | mean | 95% bootstrap interval | 95% Welch t interval |",
            "|---|---|---|---|---|---|---|---|",
            *at_minutes,
        ]
    return lines


def before_fix(out: Path, group: list[dict]) -> str:
    """How many of a system's runs on an env were made before the dropout-mask fix and are changed by it."""
    names = [f"{v['system']}__{v['env']}__{v['seed']}" for v in group]
    made = [name for name in names if not recorded(out / "runs" / f"{name}.json") and "changes it" in unrecorded(name)]
    return f"{len(made)} of {len(names)}" if made else "-"


def recorded(path: Path) -> bool:
    """Whether a run's JSON records what made it (runs since the dropout-mask fix do)."""
    return path.exists() and bool(json.loads(path.read_text()).get("provenance"))


def curve(rows: list[dict], last: dict) -> list[dict]:
    """The evaluations of the run whose last row is ``last``, in the order they were made."""
    key = (last["system"], last["env"], last["seed"])
    return [r for r in rows if (r["system"], r["env"], r["seed"]) == key]


def phase_diagnostics_table(out: Path) -> list[str]:
    """
    Where SPEQ's phases ran on CrossQ's critics: per system and env with phases, the Q-bias (normalised by the
    discounted Monte-Carlo return) and the critic loss at each phase's start and end, as the mean over phases
    and seeds and at the last phase.
    """
    runs: dict[tuple[str, str], list[list[dict]]] = {}
    for (system, env, _), phase_rows in load_phases(out).items():
        runs.setdefault((system, env), []).append(phase_rows)
    if not any(system.split("+")[0] == "speq_crossq" for system, _ in runs):
        return []
    lines = [
        "",
        "The phases' diagnostics, SPEQ's critics beside CrossQ's: the Q-bias / |MC return| on the buffer's last "
        "complete episodes and the critic loss (mean of 500 updates) at a phase's start and end; the mean over "
        "every phase of every seed, then the last phase's mean over seeds:",
        "",
        "| system | env | seeds | phases | Q-bias before | Q-bias after | loss at start | loss at end "
        "| last phase: Q-bias before | after | loss at start | at end |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fields = ("normalized_q_bias_before", "normalized_q_bias_after", "critic_loss_start", "critic_loss_end")
    for (system, env), group in sorted(runs.items(), key=lambda kv: (kv[0][1], system_rank(kv[0][0]))):
        every = [f"{np.nanmean([r[f] for run in group for r in run]):,.3f}" for f in fields]
        last = [f"{np.nanmean([run[-1][f] for run in group]):,.3f}" for f in fields]
        phases = np.mean([len(run) for run in group])
        lines.append(f"| {system} | {env} | {len(group)} | {phases:.1f} | " + " | ".join(every + last) + " |")
    return lines
