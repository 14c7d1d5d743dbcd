"""
Minutes per 100k and 300k env steps of SB3 SAC, the no-phase control, SPEQ and DroQ (and, asked for,
sb3-contrib's CrossQ and SPEQ's phases on it: ``--systems crossq crossq_small speq_crossq``), measured alike:
one process, one machine, the same threads, each system alone, the presets' settings (the YAML's).

    python benchmarks/end_to_end.py --envs Hopper-v5 Walker2d-v5 Ant-v5 Humanoid-v5 --threads 1 \\
        --out benchmarks/results/minutes_100k

Each system runs a short horizon: ``--random-steps`` random steps, ``--online-steps`` online steps and,
for SPEQ and ``speq_crossq``, one scheduled phase of ``--phase-updates`` updates at its end (SPEQ's compiled,
as the paper's N = 75,000 phases are; ``speq_crossq``'s the plain update), then a second phase, warm. What is
timed:

- ``t_random``: ms per random env step (env step and buffer write);
- ``t_online``: ms per online env step (env step, buffer write and the UTD online updates), the median
  of ``--chunks`` equal chunks' means;
- ``t_update``: ms per phase update, from the warm phase; ``compile``: the first phase's extra seconds,
  or, where the online critic loss runs compiled (``online_compile``: DroQ), the first online step's.

The minutes of a run of T env steps with the paper's schedule (5,000 random steps, F = 10,000,
N = 75,000, so P(100k) = 10 and P(300k) = 30 phases) are then

    minutes(T) = (5,000 t_random + (T - 5,000) t_online + P(T) N t_update) / 60,000 + compile / 60

(``compile`` once per process: SPEQ's phases, DroQ's online loss). Evaluations are not counted, for any
system. ``--out`` gets ``minutes.json`` (every figure, the arguments and the machine), ``minutes.md`` (the
per-step times) and ``summary.md`` (the minutes per env and system, their means and SPEQ's mean against each
system's, the table the results pages include); ``--tables-from minutes.json`` writes the two tables again.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_speq import SPEQ
from sb3_speq.common.callbacks import StabilizationCallback
from sb3_speq.common.phase import PhaseStats
from sb3_speq.common.schedule import phases_due
from sb3_speq.presets import make_model

SYSTEMS = ["sac", "speq_no_phases", "speq", "droq"]
#: what ``--systems`` takes: the four above (the default), sb3-contrib's CrossQ at its width and at SAC's, and
#: SPEQ's phases on the latter
CHOICES = [*SYSTEMS, "crossq", "crossq_small", "speq_crossq"]
#: the systems that run SPEQ's phases, timed with one scheduled phase and one warm phase
PHASE_SYSTEMS = ("speq", "speq_crossq")
#: the paper's schedule, which the minutes are scaled to
RANDOM_STEPS, FREQ, N_UPDATES = 5_000, 10_000, 75_000


class StepClock(BaseCallback):
    """The time of each env step's callback (one per env step with one env) and each phase's seconds."""

    def __init__(self) -> None:
        super().__init__()
        self.times: list[float] = []

    def _on_step(self) -> bool:
        self.times.append(time.perf_counter())
        return True


class PhaseClock(StabilizationCallback):
    def __init__(self) -> None:
        super().__init__()
        self.seconds: list[float] = []

    def on_phase_end(self, stats: PhaseStats) -> None:
        self.seconds.append(stats["seconds"])


def minutes(t: dict[str, float], steps: int) -> float:
    """The formula of the module docstring."""
    phases = phases_due(steps, FREQ, RANDOM_STEPS, N_UPDATES) if t["t_update"] > 0 else 0
    ms = RANDOM_STEPS * t["t_random"] + (steps - RANDOM_STEPS) * t["t_online"] + phases * N_UPDATES * t["t_update"]
    return ms / 60_000 + t["compile"] / 60


def time_system(system: str, env_id: str, args: argparse.Namespace) -> dict[str, Any]:
    """One system's short horizon, timed as the module docstring says."""
    horizon = args.random_steps + args.online_steps
    kwargs: dict[str, Any] = {"learning_starts": args.random_steps, "seed": 0, "device": args.device}
    if system in PHASE_SYSTEMS:
        kwargs.update(stabilization_freq=horizon, stabilization_steps=args.phase_updates)
    if system == "speq":  # compiled as the paper's N = 75,000 phases are ("auto" compiles from 10,000 updates)
        kwargs.update(stabilization_compile=args.phase_compile == "on")
    model = make_model(system, env_id, **kwargs)
    clock, phases = StepClock(), PhaseClock()
    start = time.perf_counter()
    model.learn(horizon, callback=[clock, phases] if system in PHASE_SYSTEMS else [clock])
    total = time.perf_counter() - start
    times = np.array([start, *clock.times])
    steps = np.diff(times)  # step i: the env step (and the update of step i - 1)
    t_random = float(steps[1 : args.random_steps].mean())  # the first step holds the env's reset
    online = steps[args.random_steps + 1 :]  # from the first step whose time holds an update
    t_online = float(np.median([c.mean() for c in np.array_split(online, args.chunks)]))
    row: dict[str, Any] = {"system": system, "env": env_id, "t_random": 1e3 * t_random, "t_online": 1e3 * t_online}
    row.update(t_update=0.0, compile=0.0, horizon_seconds=total)
    online_compiled = isinstance(model, SPEQ) and model.effective_paths()["online_compile"]
    if online_compiled:  # compiled in the first online update (SPEQ's UTD 1 stays eager: its phases compile)
        row.update(compile=max(float(online[0]) - t_online, 0.0))
    if system in PHASE_SYSTEMS:
        (first,) = phases.seconds
        warm = cast(SPEQ, model).stabilize(args.phase_updates)["seconds"]
        row.update(t_update=1e3 * warm / args.phase_updates, compile=max(first - warm, 0.0))
    row["online_compiled"] = online_compiled
    row["minutes_100k"], row["minutes_300k"] = minutes(row, 100_000), minutes(row, 300_000)
    row["gradient_steps_per_online_step"] = model.gradient_steps
    return row


def machine() -> str:
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in lscpu.splitlines() if ":" in line)
        name = fields["Model name"].strip()
        if "CPU family" in fields:  # "AMD EPYC" alone does not tell Zen 3 from Zen 5
            name += f" (CPU family {fields['CPU family'].strip()}, model {fields.get('Model', '?').strip()})"
    except (OSError, subprocess.CalledProcessError, KeyError):
        name = platform.processor() or "unknown CPU"
    return f"{name}, torch {th.__version__}, {th.get_num_threads()} thread(s)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5"])
    parser.add_argument("--systems", nargs="+", default=SYSTEMS, choices=CHOICES)
    parser.add_argument("--random-steps", type=int, default=500)
    parser.add_argument("--online-steps", type=int, default=500)
    parser.add_argument("--phase-updates", type=int, default=3_000)
    parser.add_argument("--chunks", type=int, default=10)
    parser.add_argument(
        "--phase-compile", choices=["on", "off"], default="on", help="off: time the eager phase (quick checks only)"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default="benchmarks/results/minutes")
    parser.add_argument("--tables-from", type=Path, help="a minutes.json: write its tables into --out again, timing nothing")
    args = parser.parse_args()
    if args.tables_from is not None:
        write_tables(json.loads(args.tables_from.read_text()), Path(args.out))
        return
    for flag, least in (("random_steps", 2), ("online_steps", 2), ("phase_updates", 1), ("chunks", 1), ("threads", 1)):
        if getattr(args, flag) < least:
            parser.error(f"--{flag.replace('_', '-')} must be at least {least}, got {getattr(args, flag)}")
    if args.online_steps < 2 * args.chunks:
        parser.error(f"--online-steps must be at least 2 x --chunks ({2 * args.chunks}), got {args.online_steps}")
    th.set_num_threads(args.threads)
    rows = []
    for env_id in args.envs:
        for system in args.systems:
            rows.append(time_system(system, env_id, args))
            print(json.dumps(rows[-1]), flush=True)
    write_tables({"args": vars(args), "machine": machine(), "rows": rows}, Path(args.out))


def write_tables(data: dict[str, Any], out: Path) -> None:
    """
    ``minutes.json`` (``data``: the arguments, the machine and one row per system and env), ``minutes.md`` (the
    per-step times, printed) and ``summary.md`` (minutes per env and system, their means, SPEQ's against each).
    """
    args, rows = argparse.Namespace(**data["args"]), data["rows"]
    lines = [
        f"Measured on {data['machine']}; horizon {args.random_steps:,} random + {args.online_steps:,} online steps, "
        f"SPEQ's phases {args.phase_updates:,} updates; minutes scaled to the paper's schedule "
        f"({RANDOM_STEPS:,} random steps, F = {FREQ:,}, N = {N_UPDATES:,}), evaluations not counted.",
        "",
        "| env | system | random ms/step | online ms/step | phase ms/update | compile s | min per 100k | "
        "min per 300k | 100k / SAC's |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        sac = next((s for s in rows if s["env"] == r["env"] and s["system"] == "sac"), None)
        ratio = f"{r['minutes_100k'] / sac['minutes_100k']:.2f}" if sac else "-"
        lines.append(
            f"| {r['env']} | {r['system']} | {r['t_random']:.3f} | {r['t_online']:.2f} | {r['t_update']:.3f} | "
            f"{r['compile']:.1f} | {r['minutes_100k']:.1f} | {r['minutes_300k']:.1f} | {ratio} |"
        )
    print("\n".join(lines))
    out.mkdir(parents=True, exist_ok=True)
    (out / "minutes.md").write_text("\n".join(lines) + "\n")
    (out / "summary.md").write_text(summary(rows))
    (out / "minutes.json").write_text(json.dumps(data, indent=1))


def summary(rows: list[dict[str, Any]]) -> str:
    """Minutes per 100k env steps (per 300k in brackets): a row per env, their mean, and SPEQ's mean against each."""
    systems = list(dict.fromkeys(r["system"] for r in rows))
    envs = list(dict.fromkeys(r["env"] for r in rows))
    cell = {(r["env"], r["system"]): (r["minutes_100k"], r["minutes_300k"]) for r in rows}
    lines = ["| env | " + " | ".join(f"`{s}`" for s in systems) + " |", "|---|" + "---|" * len(systems)]
    for env in envs:
        values = [cell.get((env, s)) for s in systems]
        lines.append(f"| {env} | " + " | ".join(f"{v[0]:,.0f} ({v[1]:,.0f})" if v else "-" for v in values) + " |")
    means = {s: [float(np.mean([cell[e, s][k] for e in envs if (e, s) in cell])) for k in (0, 1)] for s in systems}
    lines.append("| mean | " + " | ".join(f"{means[s][0]:,.0f} ({means[s][1]:,.0f})" for s in systems) + " |")
    if "speq" in means:
        ratios = [f"{means['speq'][0] / means[s][0]:.2f}" for s in systems]
        lines.append("| SPEQ's mean / this mean | " + " | ".join(ratios) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
