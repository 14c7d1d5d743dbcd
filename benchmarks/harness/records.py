"""What a run writes and reads: the columns, its CSV and JSON, its name and settings, the folders' states."""

from __future__ import annotations

import ast
import csv
import json
import os
from pathlib import Path
from typing import Any

#: what the harness sets itself, so that --set cannot
HARNESS_KEYS = {
    "seed": "--seeds",
    "device": "--device",
    "env": "--envs",
    "env_id": "--envs",
    "scale": "--scale",
    "preset": "--systems",
}


#: systems whose presets are retired, by the preset they differ from only in what the report does not read (the
#: held-out stop rule): their committed runs report as they did
RETIRED = {"speq_adaptive": "speq"}


def preset_of(system: str) -> str:
    """The preset name of a run's system (``speq+n25k`` -> ``speq``; a retired system -> the preset it ran on)."""
    name = system.split("__")[0].split("+")[0]
    return RETIRED.get(name, name)


#: the paper's order of systems in tables and legends
ORDER = [
    "sac",
    "speq_no_phases",
    "smr_sac",
    "droq",
    "redq",
    "smr_redq",
    "crossq_small",
    "crossq",
    "speq_crossq",
    "speq",
    "speq_adaptive",
    "speq_converged",
]


FIELDS = [
    "system",
    "env",
    "seed",
    "scale",
    "budget_of",
    "env_steps",
    "gradient_steps",
    "wall_seconds",
    "mean_return",
    "std_return",
    "phases",
    "resumed_at",
]


#: updates made, and what early stopping reports (nan for the fields a fixed-N phase does not report)
EARLY_STOP_FIELDS = ["updates", "stopped_early", "val_best_step", "val_seconds"]


#: the systems of the paper's claim at equal env steps, in the order of its table
CLAIM = ["sac", "speq_no_phases", "speq", "droq"]


#: SPEQ over DroQ in the paper's Table 1 (300k env steps, mean over 4 envs): gradient steps, time, score
PAPER_RATIOS = (5.4 / 12.3, 462 / 963, 4730 / 4673)


#: how a run's score is read off its CSV, everywhere
SCORE_RULE = (
    "a run's score is its last evaluation, the final model's ({episodes}); 'mean at end' is the mean over "
    "every evaluation at its last env step (SPEQ: before and after its last phase, the same actor)"
)


#: axis labels of the figures, with units
AXIS_LABELS = {
    "env_steps": "env steps",
    "gradient_steps": "gradient steps (each update of each network counted once)",
    "mean_return": "return (mean of eval episodes)",
    "minutes": "minutes (measured alike: benchmarks/end_to_end.py)",
}


#: one row per stabilization phase of a SPEQ run (``<out>/phases/<name>.csv``)
PHASE_FIELDS = [
    "phase",
    "env_steps",
    "seconds",
    "critic_loss_start",
    "critic_loss_end",
    "q_bias_before",
    "q_bias_after",
    "normalized_q_bias_before",
    "normalized_q_bias_after",
    "mc_return",
    "return_before",
    "return_after",
    *EARLY_STOP_FIELDS,
]


def write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    """``rows`` as a CSV at ``path`` (its folder made)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(rows)


def write_run(out: Path, result: dict[str, Any]) -> None:
    """A finished run's files: its phases' CSV and settings first, then its CSV at once (a run is done only then)."""
    path = out / "runs" / f"{result['name']}.csv"
    tmp = path.with_suffix(".tmp")
    write_csv(tmp, FIELDS, result["rows"])
    if result["phase_rows"]:
        write_csv(out / "phases" / f"{result['name']}.csv", PHASE_FIELDS, result["phase_rows"])
    # what the run ran with, and what made it (the code, the libraries, the paths its updates took)
    recorded = {**result["settings"], "provenance": result.get("provenance", [])}
    path.with_suffix(".json").write_text(json.dumps(recorded, indent=1) + "\n")
    os.replace(tmp, path)


def run_states(out: Path) -> list[tuple[str, str, list[dict], dict[str, Any] | None]]:
    """
    Every run under ``out``: its name, ``"done"`` (its CSV) or ``"in progress"`` (its checkpoint), its
    evaluations so far, and for a run in progress its checkpoint's state (elapsed seconds, settings).
    """
    states: list[tuple[str, str, list[dict], dict[str, Any] | None]] = []
    finished = {path.stem: path for path in sorted((out / "runs").glob("*.csv"))}
    for name, path in finished.items():
        with path.open() as f:
            states.append((name, "done", list(csv.DictReader(f)), None))
    checkpoints = sorted((out / "checkpoints").glob("*/state.json"))
    for state_path in checkpoints:
        name = state_path.parent.name
        if name.endswith(".tmp") or name.removesuffix(".old") in finished:
            continue  # a checkpoint being written, or the spare of a finished run
        if name.endswith(".old") and (state_path.parents[1] / name.removesuffix(".old")).exists():
            continue  # the previous checkpoint, while the new one replaces it
        state = json.loads(state_path.read_text())
        states.append((name.removesuffix(".old"), "in progress", state["rows"], state))
    return states


def status(out: Path, export: Path | None = None) -> list[str]:
    """
    A table of how far every run under ``out`` has got; with ``export``, each run in progress's evaluations
    so far as ``<export>/<name>.csv`` (and its settings as ``.json``), columns as a finished run's CSV.
    """
    lines = [
        "| run | state | env steps | gradient steps | last score | wall minutes so far | resumed at |",
        "|---|---|---|---|---|---|---|",
    ]
    states = run_states(out)
    if not states:
        return [f"no runs under {out} (neither finished in {out / 'runs'} nor checkpointed in {out / 'checkpoints'})"]
    for name, state, evaluations, checkpoint in states:
        last = evaluations[-1] if evaluations else {}
        seconds = checkpoint["elapsed"] if checkpoint is not None else float(last.get("wall_seconds", 0.0))
        cells = [int(last.get("env_steps", 0)), int(last.get("gradient_steps", 0))]
        score = f"{float(last['mean_return']):,.1f}" if last else "no evaluation yet"
        resumed = last.get("resumed_at", "") or "-"
        lines.append(f"| {name} | {state} | {cells[0]:,} | {cells[1]:,} | {score} | {seconds / 60:,.1f} | {resumed} |")
        if export is not None and checkpoint is not None:
            write_csv(export / f"{name}.csv", FIELDS, evaluations)
            (export / f"{name}.json").write_text(json.dumps(checkpoint["settings"], indent=1) + "\n")
    return lines


def load(out: Path) -> list[dict]:
    rows = []
    for path in sorted((out / "runs").glob("*.csv")):
        with path.open() as f:
            for row in csv.DictReader(f):
                for key in ("seed", "env_steps", "gradient_steps"):
                    row[key] = int(row[key])
                for key in ("scale", "wall_seconds", "mean_return", "std_return"):
                    row[key] = float(row[key])
                rows.append(row)
    return rows


def load_phases(out: Path) -> dict[tuple[str, str, str], list[dict]]:
    """The per-phase CSVs, by (system, env, seed); columns a run did not write are nan."""
    runs = {}
    for path in sorted((out / "phases").glob("*.csv")) if (out / "phases").exists() else []:
        with path.open() as f:
            phase_rows = [{k: float(v) if k != "phase" else int(v) for k, v in r.items()} for r in csv.DictReader(f)]
        for r in phase_rows:
            for key in PHASE_FIELDS:
                r.setdefault(key, float("nan"))
        system, env, seed = path.stem.split("__")[:3]
        runs[(system, env, seed)] = phase_rows
    return runs


def run_name(system: str, env_id: str, seed: int, args: dict) -> str:
    """``<system>[+<tag>]__<env>__<seed>[__budget-<system>]``, the name of a run's files."""
    system = f"{system}+{args['tag']}" if args.get("tag") else system
    return f"{system}__{env_id}__{seed}" + (f"__budget-{args['budget_of']}" if args["budget_of"] else "")


def run_settings(preset: str, args: dict) -> dict[str, Any]:
    """What a run's numbers depend on, recorded beside its CSV and in its checkpoint."""
    keys = ("steps", "scale", "budget_of", "eval_episodes", "eval_every")
    settings = {"preset": preset, "overrides": repr(sorted(args.get("overrides", {}).items())), **{k: args[k] for k in keys}}
    if args.get("env_kwargs"):  # only when given: runs made before --env-set existed keep their settings
        settings["env_kwargs"] = repr(sorted(args["env_kwargs"].items()))
    return settings


def settings_changed(recorded: dict[str, Any], wanted: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """
    The settings that differ, as (recorded, now), over the keys of both; ``overrides`` and ``env_kwargs``
    compared as values (a dict's keys in another order are the same setting).
    """

    def value(key: str, settings: dict[str, Any]) -> Any:
        text = settings.get(key)
        if key in ("overrides", "env_kwargs") and isinstance(text, str):
            try:
                return dict(ast.literal_eval(text))
            except (ValueError, SyntaxError, TypeError):
                return text
        return text

    keys = [*wanted, *(k for k in recorded if k not in wanted and k != "provenance")]
    return {k: (recorded.get(k), wanted.get(k)) for k in keys if value(k, recorded) != value(k, wanted)}


def episodes_text(out: Path) -> str:
    """How many episodes each evaluation of the runs under ``out`` had, as their JSONs recorded (``--eval-episodes``)."""
    counts = set()
    for path in (out / "runs").glob("*.json"):
        if path.with_suffix(".csv").exists() and "eval_episodes" in (recorded := json.loads(path.read_text())):
            counts.add(int(recorded["eval_episodes"]))
    if not counts:
        return "episodes per evaluation not recorded"
    if len(counts) == 1:
        n = counts.pop()
        return f"{n} episode{'' if n == 1 else 's'}"
    return f"{' or '.join(map(str, sorted(counts)))} episodes, as each run recorded"


def system_rank(system: str) -> tuple[int, str]:
    """Where a system goes in tables and legends: the paper's order, then the others (tagged variants) by name."""
    return (ORDER.index(system) if system in ORDER else len(ORDER), system)


def load_minutes(path: Path | None) -> dict[tuple[str, str], dict]:
    """The per-(system, env) timings of ``benchmarks/end_to_end.py`` (its ``minutes.json``)."""
    if path is None:
        return {}
    return {(r["system"], r["env"]): r for r in json.loads(path.read_text())["rows"]}


def measured_minutes(timing: dict[tuple[str, str], dict], row: dict) -> float:
    """
    The minutes a row's run took to its env steps and phase updates at the timings measured alike (end_to_end.py's
    formula with the run's own scale; phase updates from its gradient steps); nan without a timing for its system
    and env.
    """
    system = row["system"].split("+")[0]
    t = timing.get((system, row["env"]))
    if t is None and system.startswith("speq") and phase_updates(row) > 0:
        # SPEQ's phase variants (a stop rule) are timed as SPEQ: the same online steps, per phase update
        t = timing.get(("speq", row["env"]))
    if t is None:
        return float("nan")
    random_steps = max(int(5_000 * row["scale"]), 1)
    online = max(row["env_steps"] - random_steps, 0)
    ms = min(row["env_steps"], random_steps) * t["t_random"] + online * t["t_online"]
    updates = phase_updates(row) if t["t_update"] > 0 else 0
    ms += updates * t["t_update"]
    return ms / 60_000 + (t["compile"] / 60 if updates else 0.0)


def phase_updates(row: dict) -> float:
    """A run's phase updates to a row: its gradient steps beyond the online ones that its preset makes (SAC, SPEQ:
    2 critics + the actor per online step; DroQ: 20 updates of 2 critics + the actor), over its critics."""
    from sb3_speq.presets import PRESETS, dry_count

    preset = preset_of(row["system"])
    random_steps = max(int(5_000 * row["scale"]), 1)
    if preset not in PRESETS:
        online = max(row["env_steps"] - random_steps, 0)
        return max(row["gradient_steps"] - 3 * online, 0) / 2
    count = dry_count(preset, row["env_steps"], random_steps, row["scale"], stabilization_freq=0)
    return max(row["gradient_steps"] - count.total, 0) / count.n_critics
