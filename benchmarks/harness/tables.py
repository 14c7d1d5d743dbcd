"""The tables of ``report``: the aggregate, the claim against DroQ, the differences, the phases, what made the runs."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np

from harness.records import CLAIM, ORDER, PAPER_RATIOS, load_phases, phase_updates, preset_of, system_rank
from harness.stats import bootstrap_ci, difference_ci, interval_cells, iqm, mean_std, sample_std, welch_ci


def phase_variant_table(final: dict[tuple[str, str, int], dict]) -> list[str]:
    """
    Per env where more than one system made phases (SPEQ's fixed N, a tagged N, a stop rule): per seed the
    phase updates, gradient steps, minutes and score, and their mean +- sample std.
    """
    lines: list[str] = []
    for env in sorted({k[1] for k in final}):
        runs = {k: v for k, v in final.items() if k[1] == env and phase_updates(v) > 0}
        systems = sorted({k[0] for k in runs}, key=lambda s: (s.split("+")[0] not in ORDER, s))
        if len(systems) < 2:
            continue
        lines += ["", f"{env}: the systems with phases, per seed (score rule as above):", ""]
        lines += ["| system | seed | phase updates | gradient steps | minutes | score |", "|---|---|---|---|---|---|"]
        for s in systems:
            group = [runs[k] for k in sorted(k for k in runs if k[0] == s)]
            for v in group:
                lines.append(
                    f"| {s} | {v['seed']} | {phase_updates(v):,.0f} | {v['gradient_steps']:,.0f} | "
                    f"{v['minutes']:,.1f} | {v['mean_return']:,.1f} |"
                )
            cells = [[phase_updates(v) for v in group], [v["gradient_steps"] for v in group]]
            lines.append(
                f"| {s} | mean of {len(group)} | {mean_std(cells[0], 0)} | {mean_std(cells[1], 0)} | "
                f"{mean_std([v['minutes'] for v in group])} | {mean_std([v['mean_return'] for v in group])} |"
            )
    return lines


def claim_table(final: dict[tuple[str, str, int], dict], minutes_path: Path | None) -> list[str]:
    """
    The paper's claim at equal env steps: SAC, the no-phase control, SPEQ and DroQ per env and over the envs
    that SPEQ and DroQ both ran, SPEQ's ratios to DroQ beside the paper's, and what the phases and the
    critics each add and SPEQ's difference to DroQ (differences of means with bootstrap intervals).
    """
    systems = [s for s in CLAIM if any(k[0] == s for k in final)]
    if "speq" not in systems or len(systems) < 2:  # no untagged comparison: a tagged variant's differences only
        return differences_table(final, [])
    envs = sorted({k[1] for k in final if k[0] in systems})
    runs = {(s, e): [v for k, v in final.items() if k[:2] == (s, e)] for s in systems for e in envs}
    runs = {k: v for k, v in runs.items() if v}
    source = f"`{minutes_path}`" if minutes_path else "the runs' own wall clocks (shared cores: upper bounds)"
    lines = ["", f"Against DroQ at equal env steps (score rule and +- as above; minutes: {source}):", ""]
    lines += ["| env | system | seeds | gradient steps | minutes | score | mean at end |", "|---|---|---|---|---|---|---|"]
    for (s, e), group in sorted(runs.items(), key=lambda kv: (kv[0][1], CLAIM.index(kv[0][0]))):
        lines.append(
            f"| {e} | {s} | {', '.join(str(v['seed']) for v in group)} | "
            f"{np.mean([v['gradient_steps'] for v in group]):,.0f} | {np.mean([v['minutes'] for v in group]):,.1f} | "
            f"{mean_std([v['mean_return'] for v in group])} | {mean_std([v['end_mean'] for v in group])} |"
        )
    both = [e for e in envs if ("speq", e) in runs and ("droq", e) in runs]
    if both:
        lines += ["", f"SPEQ / DroQ over {', '.join(both)} (means of the per-env means):", ""]
        lines += ["| | gradient steps | minutes | score |", "|---|---|---|---|"]
        lines.append(
            f"| the paper (Table 1, 300k, 4 envs) | {PAPER_RATIOS[0]:.2f} | {PAPER_RATIOS[1]:.2f} | {PAPER_RATIOS[2]:.2f} |"
        )
        # the same ratios where both systems have several seeds, and per env: how much each env weighs in
        seeded = [e for e in both if min(len(runs[("speq", e)]), len(runs[("droq", e)])) > 1]
        subsets = [("measured", both)]
        if seeded and seeded != both:
            subsets.append((f"measured, where both have several seeds ({', '.join(seeded)})", seeded))
        subsets += [(f"measured, {e} alone", [e]) for e in both] if len(both) > 1 else []
        for label, subset in subsets:
            lines.append(f"| {label} | " + " | ".join(f"{r:.2f}" for r in speq_over_droq(runs, subset)) + " |")
    return lines + differences_table(final, both)


def speq_over_droq(runs: dict[tuple[str, str], list[dict]], envs: list[str]) -> list[float]:
    """SPEQ's gradient steps, minutes and score over DroQ's on ``envs``: ratios of the means of the per-env means."""

    def per_env(system: str, key: str) -> float:
        return float(np.mean([np.mean([v[key] for v in runs[(system, e)]]) for e in envs]))

    return [per_env("speq", key) / per_env("droq", key) for key in ("gradient_steps", "minutes", "mean_return")]


def differences_table(final: dict[tuple[str, str, int], dict], both: list[str]) -> list[str]:
    """
    What the phases and the critics each add, and SPEQ against DroQ (named where ``both``, the envs where both
    ran, is not empty), per env: differences of mean scores with bootstrap intervals; each tagged variant's
    among its own systems too.
    """
    lines: list[str] = []
    envs = sorted({k[1] for k in final})
    pairs = [
        ("speq", "speq_no_phases", "phases"),
        ("speq_no_phases", "sac", "critics"),
        ("speq", "sac", "both"),
        ("speq", "droq", "against DroQ"),
    ]
    # a tagged variant (--tag T) gets the same differences among its own systems: speq+T - sac+T, ...
    tags = sorted({k[0].split("+", 1)[1] for k in final if "+" in k[0]})
    pairs += [(f"{a}+{tag}", f"{b}+{tag}", f"{what} ({tag})") for tag in tags for a, b, what in pairs]
    scores: dict[tuple[str, str], list[float]] = {}
    for key, v in final.items():
        scores.setdefault(key[:2], []).append(v["mean_return"])
    differences = []
    for e in envs:
        for a, b, what in pairs:
            if scores.get((a, e)) and scores.get((b, e)):
                x, y = np.array(scores[(a, e)]), np.array(scores[(b, e)])
                differences.append(f"| {e} | {what}: {a} - {b} | {interval_cells(x, y, a, b)} |")
    if differences:
        against = ", and SPEQ against DroQ" if both else ""  # named only where DroQ's runs are in the table
        lines += [
            "",
            f"What the phases and the critics add{against} (difference of mean scores; 95% intervals: the percentile "
            "bootstrap, seeds resampled within each system, which under-covers with three seeds a side, and Welch's t, "
            "which does not assume equal spreads; an interval that holds 0 means the two cannot be told apart):",
            "",
        ]
        lines += [
            "| env | difference | mean | 95% bootstrap interval | 95% Welch t interval |",
            "|---|---|---|---|---|",
            *differences,
        ]
    return lines


def aggregate(
    final: dict[tuple[str, str, int], dict], systems: list[str], envs: list[str], minutes_label: str
) -> tuple[list[str], dict[str, dict]]:
    """
    The aggregate table of ``systems`` over ``envs``: each run's score divided by the best mean over seeds of
    these systems on its env, the IQM with a bootstrap interval stratified by env; the table and its figures.
    """
    present = {k[:2] for k in final}
    means = {
        e: [np.mean([v["mean_return"] for k, v in final.items() if k[:2] == (s, e)]) for s in systems if (s, e) in present]
        for e in envs
    }
    best = {e: max(values) for e, values in means.items()}
    normalised = [e for e in envs if min(means[e]) > 0]  # score / best means nothing where returns are not positive
    lines = [f"| system | gradient steps | {minutes_label} | final score mean +- std | normalised IQM [95% CI] | runs |"]
    lines += ["|---|---|---|---|---|---|"]
    summary = {}
    for s in systems:
        runs = [v for k, v in final.items() if k[0] == s and k[1] in envs]
        scores = np.array([v["mean_return"] for v in runs])
        by_env = [np.array([v["mean_return"] / best[e] for v in runs if v["env"] == e]) for e in normalised]
        by_env = [g for g in by_env if len(g)]
        lo, hi = bootstrap_ci(by_env, iqm) if by_env else (math.nan, math.nan)
        summary[s] = {
            "gradient_steps": float(np.mean([v["gradient_steps"] for v in runs])),
            "minutes": float(np.mean([v["minutes"] for v in runs])),
            "score_mean": float(scores.mean()),
            "score_std": sample_std(scores),
            "iqm": iqm(np.concatenate(by_env)) if by_env else math.nan,
            "iqm_ci": [lo, hi],
            "runs": len(runs),
        }
        m = summary[s]
        cell = f"{m['iqm']:.2f} [{lo:.2f}, {hi:.2f}]" if by_env else "n/a: no env with positive mean scores"
        lines.append(f"| {s} | {m['gradient_steps']:,.0f} | {m['minutes']:.1f} | {mean_std(scores)} | {cell} | {len(runs)} |")
    left_out = [e for e in envs if e not in normalised]
    if left_out:
        lines += ["", f"Left out of the normalised IQM (a mean score not above 0): {', '.join(left_out)}."]
    return lines, summary


def budget_runs(rows: list[dict]) -> list[dict]:
    """
    The rows of the runs stopped at a gradient budget (Figure 3), with the budget's own system's runs: run
    without a budget, they end exactly on it.
    """
    budget_rows = [r for r in rows if r["budget_of"]]
    budgeted = {(r["system"], r["env"]) for r in budget_rows}
    owners = {r["budget_of"] for r in budget_rows}
    return budget_rows + [
        r for r in rows if not r["budget_of"] and r["system"] in owners and (r["system"], r["env"]) not in budgeted
    ]


def budget_table(budget_rows: list[dict]) -> list[str]:
    """Figure 3 as a table: each system's final score and env steps within the same gradient budget."""
    if not budget_rows:
        return []
    last: dict[tuple[str, str, int], dict] = {}
    for r in budget_rows:
        key = (r["system"], r["env"], r["seed"])
        if key not in last or r["env_steps"] >= last[key]["env_steps"]:
            last[key] = r
    envs = sorted({k[1] for k in last})
    budget_of = sorted({r["budget_of"] for r in budget_rows if r["budget_of"]})
    lines = [
        "",
        f"At the gradient budget of {', '.join(budget_of)} (Figure 3): final score mean +- std over seeds, "
        "and the env steps each system reached within the budget",
        "",
        "| system | " + " | ".join(f"{e} score | {e} env steps" for e in envs) + " | gradient steps |",
        "|---|" + "---|---|" * len(envs) + "---|",
    ]
    for s in sorted({k[0] for k in last}, key=system_rank):
        cells = []
        for e in envs:
            runs = [v for k, v in last.items() if k[0] == s and k[1] == e]
            if runs:
                scores = [v["mean_return"] for v in runs]
                cells += [f"{mean_std(scores)} ({len(runs)})", f"{np.mean([v['env_steps'] for v in runs]):,.0f}"]
            else:
                cells += ["-", "-"]
        grads = np.mean([v["gradient_steps"] for k, v in last.items() if k[0] == s])
        lines.append(f"| {s} | " + " | ".join(cells) + f" | {grads:,.0f} |")
    return lines


def per_env_table(final: dict[tuple[str, str, int], dict], systems: list[str], envs: list[str]) -> list[str]:
    """Each system's final score per env: mean +- sample std over seeds, and the number of runs."""
    lines = ["", "Per environment (final score mean +- sample std over seeds; one run: its score):", ""]
    lines += ["| system | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    for s in systems:
        cells = []
        for e in envs:
            scores = [v["mean_return"] for k, v in final.items() if k[0] == s and k[1] == e]
            cells.append(f"{mean_std(scores)} ({len(scores)})" if scores else "-")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return lines


def provenance_table(out: Path) -> list[str]:
    """
    The commits the runs under ``out`` come from (each stretch of a resumed run counts), and the runs that
    recorded none: those were made before runs recorded their provenance, before the dropout-mask fix.
    """
    by_commit: dict[str, list[str]] = {}
    for path in sorted((out / "runs").glob("*.json")):
        if not path.with_suffix(".csv").exists():
            continue
        stretches = json.loads(path.read_text()).get("provenance", [])
        if not stretches:
            by_commit.setdefault(unrecorded(path.stem), []).append(path.stem)
        for entry in stretches:
            dirty = {True: ", dirty tree", False: "", None: ""}[entry.get("dirty")]
            paths = f"; phases {entry['phase_path']}" if "phase_path" in entry else ""
            paths += f", online compiled: {entry['online_compile']}" if "online_compile" in entry else ""
            key = f"{entry['commit'][:12]}{dirty} (torch {entry['torch']}{paths})"
            by_commit.setdefault(key, []).append(f"{path.stem} from {entry['from_env_steps']:,}")
    for path in sorted((out / "runs").glob("*.csv")):
        if not path.with_suffix(".json").exists():
            by_commit.setdefault(unrecorded(path.stem), []).append(path.stem)
    if not by_commit:
        return []
    lines = [
        "",
        "What made the runs (each stretch of a resumed run from its env step on). 'not recorded': made before runs "
        "recorded their commit, so before the dropout-mask fix, which changes SPEQ's phases and the compiled "
        "online loss of DroQ wherever dropout is on and two hidden layers have the same width (by the run's preset):",
        "",
        "| commit | runs |",
        "|---|---|",
    ]
    for key, names in sorted(by_commit.items(), key=lambda kv: (kv[0].startswith("not recorded"), kv[0])):
        lines.append(f"| {key} | {len(names)}: {', '.join(names)} |")
    return lines


def unrecorded(name: str) -> str:
    """The provenance row of a run made before runs recorded one: whether the dropout-mask fix can change it."""
    from sb3_speq.presets import PRESETS

    spec = PRESETS.get(preset_of(name))
    if spec is None:
        return "not recorded (a system this version has no preset for)"
    kwargs, dropout = spec.kwargs, spec.policy_kwargs.get("dropout_rate", 1.0 if spec.env_dropout else 0.01)
    phases = kwargs.get("stabilization_freq", 1) != 0
    compiled_online = int(kwargs.get("gradient_steps", 1)) * int(kwargs.get("sample_reuse", 1)) > 1
    if spec.algo == "speq" and dropout > 0 and (phases or compiled_online):
        return "not recorded: made before the mask fix, which changes it"
    return "not recorded: untouched by the mask fix (no phases, no compiled online loss, or no dropout)"


def phase_table(out: Path) -> list[str]:
    """Per system and env: phases, the updates they made, how many stopped early, the stop rule's share of phase time."""
    by_key: dict[tuple[str, str], list[list[dict]]] = {}
    for (system, env, _), phase_rows in load_phases(out).items():
        by_key.setdefault((system, env), []).append(phase_rows)
    if not by_key:
        return []
    lines = [
        "",
        "Stabilization phases, per run (mean over seeds; checking share = the stop rule's checks' time / phase time; "
        "'-': not recorded by runs made before the column existed):",
        "",
    ]
    lines += ["| system | env | runs | phases | phase updates | per phase | stopped early | phase minutes | checking share |"]
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    for (system, env), runs in sorted(by_key.items(), key=lambda kv: (kv[0][1], system_rank(kv[0][0]))):
        updates = [sum(r["updates"] for r in run) for run in runs]
        phases = [len(run) for run in runs]
        seconds = [sum(r["seconds"] for r in run) for run in runs]
        early = [sum(r["stopped_early"] == 1.0 for r in run) for run in runs]
        val = [sum(r["val_seconds"] for r in run) for run in runs]
        known = np.isfinite(updates).all()
        share = f"{np.sum(val) / np.sum(seconds):.1%}" if np.isfinite(val).all() and np.sum(seconds) > 0 else "-"
        lines.append(
            f"| {system} | {env} | {len(runs)} | {np.mean(phases):.1f} | "
            + (f"{np.mean(updates):,.0f} | {np.sum(updates) / np.sum(phases):,.0f}" if known else "- | -")
            + f" | {np.sum(early)} of {np.sum(phases)} | {np.mean(seconds) / 60:.1f} | {share} |"
        )
    return lines


def sawtooth_table(rows: list[dict], out: Path) -> list[str]:
    """
    Hopper's sawtooth, counted: for each phase at step S with a next phase at S + F, whether the return rises
    from right after the phase to S + F/2 and then falls back by S + F (before the next phase). The runs without
    phases, over the same windows (from S itself), give how often noise alone does both.
    """
    phases = load_phases(out)
    windows: dict[str, set[tuple[int, int]]] = {}
    for (_, env, _), run in phases.items():
        steps = sorted(int(p["env_steps"]) for p in run)
        windows.setdefault(env, set()).update(itertools.pairwise(steps))
    evals: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in rows:  # the first evaluation at a step is the one before its phase
        evals.setdefault((r["system"], r["env"], str(r["seed"])), {}).setdefault(r["env_steps"], r["mean_return"])
    counts: dict[tuple[str, str], list[int]] = {}
    for key, at in evals.items():
        after = {int(p["env_steps"]): p["return_after"] for p in phases.get(key, [])}
        for start, end in sorted(windows.get(key[1], ())):
            middle, base = (start + end) // 2, after.get(start) if after else at.get(start)
            if base is None or middle not in at or end not in at:
                continue
            rises = int(at[middle] > base)
            count = counts.setdefault((key[1], key[0]), [0, 0, 0])
            count[0], count[1], count[2] = count[0] + 1, count[1] + rises, count[2] + int(rises and at[end] < at[middle])
    if not counts:
        return []
    lines = ["", "Hopper's sawtooth, per env (phase at S, next at S + F; without phases: the same windows from S):", ""]
    lines += ["| env | system | windows | rises by S + F/2 | rises, then falls back by S + F |", "|---|---|---|---|---|"]
    for (env, system), (n, rises, both) in sorted(counts.items()):
        lines.append(f"| {env} | {system} | {n} | {rises} of {n} | {both} of {n} |")
    return lines


def before_after_table(final: dict[tuple[str, str, int], dict], before: dict[tuple[str, str, int], dict]) -> list[str]:
    """
    Runs kept from before a fix (``<out>/before_mask_fix/runs/``) against the runs that replace them, per
    system and env where both exist: the mean scores, new - old, and its Welch and bootstrap intervals.
    """
    pairs = sorted({k[:2] for k in before} & {k[:2] for k in final}, key=lambda k: (k[1], system_rank(k[0])))
    if not pairs:
        return []
    lines = [
        "",
        "Before and after the dropout-mask fix (the runs in before_mask_fix/ against the runs that replace them; "
        "score rule as above; an interval that holds 0: the fix's effect cannot be told from the seeds' spread):",
        "",
        "| env | system | before (seeds) | after (seeds) | after - before | 95% Welch t | 95% bootstrap |",
        "|---|---|---|---|---|---|---|",
    ]
    for system, env in pairs:
        old = np.array([v["mean_return"] for k, v in sorted(before.items()) if k[:2] == (system, env)])
        new = np.array([v["mean_return"] for k, v in sorted(final.items()) if k[:2] == (system, env)])
        if len(old) > 1 and len(new) > 1:
            welch, boot = welch_ci(new, old), difference_ci(new, old)
            intervals = f"[{welch[0]:,.1f}, {welch[1]:,.1f}] | [{boot[0]:,.1f}, {boot[1]:,.1f}]"
        else:
            intervals = "none: one seed on a side | none: one seed on a side"
        lines.append(
            f"| {env} | {system} | {mean_std(old)} ({len(old)}) | {mean_std(new)} ({len(new)}) | "
            f"{new.mean() - old.mean():,.1f} | {intervals} |"
        )
    return lines
