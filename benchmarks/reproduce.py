"""
Reproduce the paper's comparisons: run systems x environments x seeds, one CSV row per evaluation,
then Table 1, the figures and aggregate metrics (IQM with bootstrap confidence intervals).

    # run (resumable: finished runs are skipped), then report
    python benchmarks/reproduce.py run --envs Hopper-v5 InvertedDoublePendulum-v5 \\
        --systems sac droq speq --seeds 0 1 2 --steps 5000 --scale 0.1 --workers 2 --out results/cpu
    python benchmarks/reproduce.py report --out results/cpu

    # the paper's full settings (300k steps, F = 10k, N = 75k), e.g. on a GPU machine
    python benchmarks/reproduce.py run --envs Hopper-v5 Walker2d-v5 Ant-v5 Humanoid-v5 \\
        --systems sac droq redq smr_sac smr_redq speq --seeds 0 1 2 3 4 --steps 300000 --device cuda

    # Figure 3: every system stopped at SPEQ's gradient budget
    python benchmarks/reproduce.py run --systems sac droq redq speq --budget-of speq --steps 300000 ...

    # a variant of a preset: constructor arguments that win over the preset's, saved and reported
    # as <system>+<tag> (here speq_adaptive+warmup35k)
    python benchmarks/reproduce.py run --systems speq_adaptive --set "early_stopping=dict(min_steps=35000)" \
        --tag warmup35k ...

    # a variant of an environment: gym.make arguments for training and evaluation (here Ant without
    # the contact forces in its observation, as the paper's Ant-v2 had them: all zero)
    python benchmarks/reproduce.py run --envs Ant-v5 --systems speq --env-set include_cfrc_ext_in_observation=False \
        --tag nocfrc ...

``--scale`` shrinks the random start steps, F, N and the evaluation interval together; ``--steps``
is the number of env steps itself. Evaluation as in the paper: every 1,000 env steps (scaled), 10
deterministic episodes on a separate env. Every figure and table is labelled with the scale it ran at.

A run is checkpointed under ``<out>/checkpoints/<run>/`` at each evaluation and continues from there when
started again. ``kill -USR1 <pid>`` (every process that trains a run: ``pkill -USR1 -f "reproduce.py run"``)
checkpoints it after the env step in progress, and it trains on: do it before a machine is taken away.
``status --out DIR`` lists every run there, done or in progress, with its env steps and last score so far
(``--export DIR2`` writes each unfinished run's evaluations so far as CSVs).
"""

from __future__ import annotations

import argparse
import ast
import csv
import hashlib
import itertools
import json
import math
import os
import platform
import random
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, cast

import numpy as np
from external_anchors import DRAWN, anchor_table, draw_bands, load_anchors

#: what the harness sets itself, so that --set cannot
HARNESS_KEYS = {
    "seed": "--seeds",
    "device": "--device",
    "env": "--envs",
    "env_id": "--envs",
    "scale": "--scale",
    "preset": "--systems",
}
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
#: set by SIGUSR1: the run in training saves its checkpoint at the next env step, then trains on
#: (a plain dict, not a ``threading.Event``: Ray pickles this script's functions with their globals)
CHECKPOINT_NOW = {"asked": False}


def checkpoint_on_signal() -> None:
    """Let SIGUSR1 ask for a checkpoint now, instead of ending the process (main thread only)."""
    if hasattr(signal, "SIGUSR1") and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGUSR1, lambda signum, frame: CHECKPOINT_NOW.update(asked=True))


def run_one(system: str, env_id: str, seed: int, args: dict) -> str:
    """Train one (system, env, seed), evaluating as it goes, unless done; writes ``<out>/runs/<name>.csv``."""
    name = run_name(system, env_id, seed, args)
    if (Path(args["out"]) / "runs" / f"{name}.csv").exists():
        return f"skip {name} (done)"
    result = train_run(system, env_id, seed, args)
    write_run(Path(args["out"]), result)
    shutil.rmtree(Path(args["out"]) / "checkpoints" / name, ignore_errors=True)
    return done_message(result)


def done_message(result: dict[str, Any]) -> str:
    last = result["rows"][-1]
    return f"done {result['name']}: return {last['mean_return']} after {last['env_steps']} steps in {last['wall_seconds']} s"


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


def save_checkpoint(checkpoint: Path, model: Any, state: dict[str, Any], eval_env: Any) -> None:
    """
    Everything a run needs to continue, in ``checkpoint``: the model with its optimizers, the replay buffer,
    the RNG states (the evaluation env's too: the evaluations go on as they would have) and ``state`` (the
    rows so far, elapsed seconds, settings); the old one goes only once the new one is in place.
    """
    import torch as th

    tmp = checkpoint.with_name(checkpoint.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    model.save(tmp / "model.zip")
    model.save_replay_buffer(tmp / "replay_buffer.pkl")
    rng = {"torch": th.get_rng_state(), "numpy": np.random.get_state(), "random": random.getstate()}
    rng["eval_env"] = eval_env.unwrapped.np_random.bit_generator.state
    th.save(rng, tmp / "rng.pt")
    (tmp / "state.json").write_text(json.dumps(state))
    old = checkpoint.with_name(checkpoint.name + ".old")
    if checkpoint.exists():
        os.replace(checkpoint, old)
    os.replace(tmp, checkpoint)
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(checkpoint: Path, model: Any, device: str, eval_env: Any) -> Any:
    """
    The model of ``checkpoint`` (in place of ``model``, on its env) with its replay buffer, and the RNG states
    (``eval_env``'s too, where the checkpoint has it: those made before it restart the evaluations from the seed).
    """
    import torch as th

    model = type(model).load(checkpoint / "model.zip", env=model.get_env(), device=device)
    model.load_replay_buffer(checkpoint / "replay_buffer.pkl")
    rng = th.load(checkpoint / "rng.pt", weights_only=False)
    th.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["random"])
    if "eval_env" in rng:
        eval_env.unwrapped.np_random.bit_generator.state = rng["eval_env"]
    return model


def git_state(root: Path) -> tuple[str, bool | None]:
    """The commit of the repository at ``root`` and whether its code (``sb3_speq``, ``benchmarks``) differs from it."""
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        changes = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--", "sb3_speq", "benchmarks"],
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)", None
    return commit.stdout.strip(), bool(changes.stdout.strip())


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(model: Any, at: int, threads: int) -> dict[str, Any]:
    """
    What made a run's numbers from env step ``at`` on (a run resumed under other code gets one entry per
    stretch): the package's commit and whether its tree was dirty, the libraries, the machine, and for SPEQ's
    engine the paths its updates take (:meth:`~sb3_speq.SPEQ.effective_paths`).
    """
    import sb3_contrib
    import stable_baselines3
    import torch as th

    import sb3_speq

    commit, dirty = git_state(Path(sb3_speq.__file__).resolve().parents[1])
    entry: dict[str, Any] = {
        "from_env_steps": at,
        "commit": commit,
        "dirty": dirty,
        "sb3_speq": sb3_speq.__version__,
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "sb3_contrib": sb3_contrib.__version__,
        "device": str(model.device),
        "threads": threads,
        "cpu": cpu_name(),
        "algorithm": type(model).__name__,
    }
    if hasattr(model, "effective_paths"):
        entry.update(model.effective_paths())
    return entry


def train_run(system: str, env_id: str, seed: int, args: dict) -> dict[str, Any]:
    """
    Train one (system, env, seed), evaluating as it goes, checkpointed under ``<out>/checkpoints/<name>/``
    (resumed from there); returns its name, rows, phase rows and settings, and writes no result.
    """
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from sb3_speq import SPEQ
    from sb3_speq.presets import dry_count, make_model, model_gradient_count
    from sb3_speq.speq.callbacks import StabilizationCallback
    from sb3_speq.speq.phase import PhaseStats

    th.set_num_threads(args["threads"])
    preset, overrides = system, args.get("overrides", {})
    if args.get("tag"):
        system = f"{preset}+{args['tag']}"  # the variant's name in file names, CSVs and the report
    name = run_name(preset, env_id, seed, args)
    recorded = run_settings(preset, args)
    scale = args["scale"]
    env_kwargs = args.get("env_kwargs", {})  # --env-set: the same arguments for training and evaluation
    env = gym.make(env_id, **env_kwargs) if env_kwargs else env_id
    model = make_model(preset, env, env_id=env_id, scale=scale, seed=seed, device=args["device"], **overrides)
    eval_env = Monitor(gym.make(env_id, **env_kwargs))  # the scores are the episodes' own returns
    eval_env.reset(seed=seed)  # the evaluations' start states follow the seed: a run's CSV can be repeated
    eval_every = args.get("eval_every") or max(int(1_000 * scale), 1)
    budget = None
    if args["budget_of"]:
        budget = dry_count(args["budget_of"], args["steps"], learning_starts=model.learning_starts, scale=scale).total
    rows: list[dict] = []
    phase_rows: list[dict] = []
    resumed_at: list[int] = []
    made_by: list[dict[str, Any]] = []
    elapsed = 0.0
    checkpoint = Path(args["out"]) / "checkpoints" / name
    if not checkpoint.exists() and checkpoint.with_name(name + ".old").exists():  # stopped while replacing it
        os.replace(checkpoint.with_name(name + ".old"), checkpoint)
    if args.get("checkpoint") and (checkpoint / "state.json").exists():
        # continue an interrupted run from its last checkpoint (the episode in progress was cut)
        state = json.loads((checkpoint / "state.json").read_text())
        changed = settings_changed(state.get("settings", recorded), recorded)
        if changed:  # checked before any run for local checkpoints; a Ray node's are checked here
            raise ValueError(f"{name}: the checkpoint {checkpoint} was made with other settings (recorded, now): {changed}")
        model = load_checkpoint(checkpoint, model, args["device"], eval_env)
        rows, phase_rows, elapsed = state["rows"], state["phase_rows"], state["elapsed"]
        resumed_at = [*state["resumed_at"], model.num_timesteps]
        made_by = state.get("provenance", [])
    made_by.append(provenance(model, model.num_timesteps, args["threads"]))
    phase_compiled: set[bool] = set()  # whether this stretch's phases ran compiled (a compilation can fail)
    start = time.perf_counter() - elapsed
    if args.get("checkpoint"):
        checkpoint_on_signal()
        print(f"{name}: training from {model.num_timesteps:,} env steps (pid {os.getpid()})", flush=True)

    def evaluate() -> None:
        result = evaluate_policy(model, eval_env, n_eval_episodes=args["eval_episodes"], deterministic=True)
        mean, std = cast(tuple[float, float], result)  # no episode lists were asked for
        rows.append(
            {
                "system": system,
                "env": env_id,
                "seed": seed,
                "scale": scale,
                "budget_of": args["budget_of"] or "",
                "env_steps": model.num_timesteps,
                "gradient_steps": model_gradient_count(model).total,
                "wall_seconds": round(time.perf_counter() - start, 2),
                "mean_return": round(float(mean), 2),
                "std_return": round(float(std), 2),
                "phases": getattr(model, "n_stabilization_phases", 0),
                "resumed_at": " ".join(map(str, resumed_at)),
            }
        )

    class EvaluateAfterPhase(StabilizationCallback):
        """Evaluates the model as each phase left it, and keeps the phase's diagnostics."""

        def on_phase_end(self, stats: PhaseStats) -> None:
            phase_compiled.add(stats.compiled)
            before = rows[-1]["mean_return"] if rows and rows[-1]["env_steps"] == model.num_timesteps else float("nan")
            evaluate()
            phase_rows.append(
                {
                    "phase": getattr(model, "n_stabilization_phases", 0),
                    "env_steps": model.num_timesteps,
                    **{k: round(stats[k], 4) for k in PHASE_FIELDS[2 : PHASE_FIELDS.index("return_before")]},
                    "return_before": before,
                    "return_after": rows[-1]["mean_return"],
                    **{k: round(stats.get(k, float("nan")), 4) for k in EARLY_STOP_FIELDS},
                }
            )

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0:
                evaluate()
            return budget is None or model_gradient_count(model).total < budget

        def _on_rollout_start(self) -> None:
            # after the update (and any phase) of the step that was just evaluated
            at = model.num_timesteps
            asked = at % eval_every == 0 or CHECKPOINT_NOW["asked"]
            if args.get("checkpoint") and asked and at > 0 and at not in resumed_at:
                CHECKPOINT_NOW["asked"] = False
                seconds = time.perf_counter() - start
                state = {"rows": rows, "phase_rows": phase_rows, "elapsed": seconds, "resumed_at": resumed_at}
                save_checkpoint(checkpoint, model, {**state, "settings": recorded, "provenance": stretches()}, eval_env)

    def stretches() -> list[dict[str, Any]]:
        """The provenance so far, this stretch's with the paths its updates really took."""
        paths = model.effective_paths() if hasattr(model, "effective_paths") else {}
        now = {**made_by[-1], **paths, "phases_compiled": sorted(phase_compiled)} if paths else made_by[-1]
        return [*made_by[:-1], now]

    max_steps = args["steps"] if budget is None else args["steps"] * 1_000  # stop on the budget instead
    callbacks: list[BaseCallback] = [Evaluate()]
    if isinstance(model, SPEQ):
        callbacks.append(EvaluateAfterPhase())
    model.learn(max_steps - model.num_timesteps, callback=callbacks, reset_num_timesteps=not resumed_at)
    # a phase can run after the last step's evaluation (it runs at the end of the rollout): the final
    # row must describe the final model and every update it made
    if not rows or (rows[-1]["env_steps"], rows[-1]["gradient_steps"]) != (
        model.num_timesteps,
        model_gradient_count(model).total,
    ):
        evaluate()
    if args.get("save_model"):  # the final model, to watch or evaluate again (kept out of git: it is large)
        Path(args["save_model"]).mkdir(parents=True, exist_ok=True)
        model.save(Path(args["save_model"]) / f"{name}.zip")
    return {"name": name, "rows": rows, "phase_rows": phase_rows, "settings": recorded, "provenance": stretches()}


def ray_node_dir(out: str) -> Path:
    """Where a Ray task keeps its run's checkpoints on the node that runs it (``SB3_SPEQ_RAY_DIR`` or ~/.cache)."""
    root = Path(os.environ.get("SB3_SPEQ_RAY_DIR") or Path.home() / ".cache" / "sb3-speq" / "ray")
    return root / f"{Path(out).name}-{hashlib.sha1(str(Path(out).resolve()).encode()).hexdigest()[:8]}"


def connect_ray(ray: Any, address: str, timeout: float = 10.0) -> None:
    """
    ``ray.init`` at ``address``, or one line naming it and why within about ``timeout`` seconds: a host:port
    (``ray://`` too) where nothing answers is found with a plain TCP connect first (Ray would retry for minutes).
    """
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if sep and port.isdigit():
        try:
            socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
        except OSError as error:
            raise SystemExit(f"--ray {address}: no Ray cluster answers there ({error})") from None
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise SystemExit(f"--ray {address}: no Ray cluster to connect to ({first})") from None


def run_on_ray(jobs: list[tuple[str, str, int]], args: dict) -> int:
    """
    Each run that is not done as one Ray task with ``num_cpus`` = ``--threads`` on the cluster at ``--ray``; its
    rows come back here and are written into ``--out``. A task that fails, or whose node dies, is retried
    (``--ray-retries``) and this says so. Returns the number of runs that failed every attempt.
    """
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise SystemExit("--ray needs Ray on this machine and every node: pip install 'sb3-speq[ray]'") from None
    out = Path(args["out"])
    todo = []
    for job in jobs:
        name = run_name(*job, args)
        if (out / "runs" / f"{name}.csv").exists():
            print(f"skip {name} (done)", flush=True)
        else:
            todo.append((name, job))
    if not todo:
        return 0
    connect_ray(ray, args["ray"])
    driver = ray.get_runtime_context().get_node_id()
    cpus = ray.cluster_resources().get("CPU", 0)
    print(
        f"Ray cluster at {args['ray']}: {len(ray.nodes())} nodes, {cpus:g} CPUs; this driver on node {driver[:12]}", flush=True
    )

    @ray.remote(num_cpus=0)
    class Tracker:
        """Where each attempt of each run started, as the tasks report it."""

        def __init__(self) -> None:
            self.events: list[tuple[str, str]] = []

        def started(self, name: str, node: str) -> None:
            self.events.append((name, node))

        def drain(self) -> list[tuple[str, str]]:
            events, self.events = self.events, []
            return events

    # on this driver's node: it lives as long as this driver, whichever other node dies
    here = NodeAffinitySchedulingStrategy(node_id=driver, soft=False)
    tracker = Tracker.options(scheduling_strategy=here).remote()  # type: ignore[attr-defined]

    @ray.remote(num_cpus=args["threads"], max_retries=args["ray_retries"], retry_exceptions=True)
    def task(name: str, job: tuple[str, str, int]) -> dict[str, Any]:
        node = ray.get_runtime_context().get_node_id()
        tracker.started.remote(name, node)  # not waited for: a task that waits gives its CPUs back meanwhile
        local = {**args, "out": str(ray_node_dir(args["out"]))}  # this node's checkpoints: resumed on this node
        result = train_run(*job, local)
        shutil.rmtree(Path(local["out"]) / "checkpoints" / name, ignore_errors=True)
        return {**result, "node": node}

    names = {task.remote(name, job): name for name, job in todo}
    attempts: dict[str, list[str]] = {}
    pending, failed = list(names), 0
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        try:
            events = ray.get(tracker.drain.remote())
        except ray.exceptions.RayError as error:  # progress only: the runs go on without it
            print(f"(progress lines lost: {type(error).__name__})", flush=True)
            events = []
        for name, node in events:
            attempts.setdefault(name, []).append(node)
            if len(attempts[name]) == 1:
                print(f"start {name} on node {node[:12]}", flush=True)
            else:
                why = f"attempt {len(attempts[name])}: the last one failed or its node died"
                print(f"retry {name} on node {node[:12]} ({why})", flush=True)
        for ref in done:
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as error:
                failed += 1
                print(f"failed {names[ref]} after {len(attempts.get(names[ref], []))} attempt(s): {error}", flush=True)
                continue
            write_run(out, result)
            print(f"{done_message(result)} on node {result['node'][:12]}", flush=True)
    return failed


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


def sample_std(values: Any) -> float:
    """The sample standard deviation (ddof = 1) of every +- here; nan for fewer than two values."""
    values = np.asarray(values, dtype=float)
    return float(values.std(ddof=1)) if len(values) > 1 else float("nan")


def mean_std(values: Any, digits: int = 1) -> str:
    """``mean +- sample std``, or the value alone for one run."""
    if len(values) == 1:
        return f"{values[0]:,.{digits}f}"
    return f"{np.mean(values):,.{digits}f} +- {sample_std(values):,.{digits}f}"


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


def load_minutes(path: Path | None) -> dict[tuple[str, str], dict]:
    """The per-(system, env) timings of ``benchmarks/end_to_end.py`` (its ``minutes.json``)."""
    if path is None:
        return {}
    return {(r["system"], r["env"]): r for r in json.loads(path.read_text())["rows"]}


def system_rank(system: str) -> tuple[int, str]:
    """Where a system goes in tables and legends: the paper's order, then the others (tagged variants) by name."""
    return (ORDER.index(system) if system in ORDER else len(ORDER), system)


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

    preset = row["system"].split("+")[0]
    random_steps = max(int(5_000 * row["scale"]), 1)
    if preset not in PRESETS:
        online = max(row["env_steps"] - random_steps, 0)
        return max(row["gradient_steps"] - 3 * online, 0) / 2
    count = dry_count(preset, row["env_steps"], random_steps, row["scale"], stabilization_freq=0)
    return max(row["gradient_steps"] - count.total, 0) / count.n_critics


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

        def per_env(system: str, key: str) -> float:
            return float(np.mean([np.mean([v[key] for v in runs[(system, e)]]) for e in both]))

        ratios = {key: per_env("speq", key) / per_env("droq", key) for key in ("gradient_steps", "minutes", "mean_return")}
        lines += ["", f"SPEQ / DroQ over {', '.join(both)} (means of the per-env means):", ""]
        lines += ["| | gradient steps | minutes | score |", "|---|---|---|---|"]
        lines.append(
            f"| the paper (Table 1, 300k, 4 envs) | {PAPER_RATIOS[0]:.2f} | {PAPER_RATIOS[1]:.2f} | {PAPER_RATIOS[2]:.2f} |"
        )
        lines.append(f"| measured | {ratios['gradient_steps']:.2f} | {ratios['minutes']:.2f} | {ratios['mean_return']:.2f} |")
    return lines + differences_table(final, both)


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
                single = [s for s, values in ((a, x), (b, y)) if len(values) < 2]
                if single:  # a bootstrap over one run would hide that side's spread
                    interval = f"none: one seed of {' and '.join(single)}"
                else:
                    lo, hi = difference_ci(x, y)
                    interval = f"[{lo:,.1f}, {hi:,.1f}]"
                differences.append(f"| {e} | {what}: {a} - {b} | {x.mean() - y.mean():,.1f} | {interval} |")
    if differences:
        against = ", and SPEQ against DroQ" if both else ""  # named only where DroQ's runs are in the table
        lines += [
            "",
            f"What the phases and the critics add{against} (difference of mean scores, 95% bootstrap interval, "
            "seeds resampled within each system):",
            "",
        ]
        lines += ["| env | difference | mean | 95% interval |", "|---|---|---|---|", *differences]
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


def report(out: Path, minutes_path: Path | None = None, anchors_path: Path | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = load(out)
    if not rows:
        raise SystemExit(f"no finished runs under {out / 'runs'}")
    timing = load_minutes(minutes_path)
    for r in rows:
        r["minutes"] = measured_minutes(timing, r) if timing else r["wall_seconds"] / 60
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    main_rows = [r for r in rows if not r["budget_of"]]
    final = final_rows(main_rows)
    systems = sorted({k[0] for k in final}, key=system_rank)
    envs = sorted({k[1] for k in final})
    scales = sorted({r["scale"] for r in rows})

    # the aggregate compares the systems on the envs where every one of them ran: an env that one system
    # lacks would give the others a normalised 1.0 of their own
    compared = [e for e in envs if all(any(k[:2] == (s, e) for k in final) for s in systems)] or envs
    left_out = f"; left out of the aggregate, not run by every system: {', '.join(sorted(set(envs) - set(compared)))}"
    lines = [
        f"# Results (scale {', '.join(map(str, scales))}; envs: {', '.join(compared)}"
        + (left_out if len(compared) < len(envs) else "")
        + ")",
        "",
    ]
    minutes_label = "minutes (measured alike)" if timing else "wall minutes"
    lines += [
        f"Score: {SCORE_RULE.format(episodes=episodes_text(out))}. +-: the sample std (ddof = 1) over runs. "
        "Normalised IQM: the interquartile mean of score / the best system's mean on that env (0 is a return of 0), "
        "with a 95% bootstrap interval that resamples seeds within each env (2,000 resamples); an env where some "
        "system's mean score is not above 0 is left out of it, as the ratio means nothing there.",
        "",
    ]
    table, summary = aggregate(final, systems, compared, minutes_label)
    lines += table
    everywhere = [s for s in systems if all(any(k[:2] == (s, e) for k in final) for e in envs)]
    if len(compared) < len(envs) and len(everywhere) >= 2:
        # the systems that ran every env, compared on all of them (normalised by the best of these systems)
        lines += ["", f"The systems that ran every env ({', '.join(everywhere)}), over all of them:", ""]
        lines += aggregate(final, everywhere, envs, minutes_label)[0]
    lines += per_env_table(final, systems, envs)
    lines += claim_table(final, minutes_path)
    budget_rows = budget_runs(rows)
    lines += budget_table(budget_rows)
    lines += phase_table(out)
    lines += phase_variant_table(final)
    lines += sawtooth_table(main_rows, out)
    anchors = load_anchors(anchors_path) if anchors_path is not None else None
    if anchors is not None:
        lines += anchor_table(anchors, final, max(r["env_steps"] for r in main_rows))
    lines += provenance_table(out)
    (out / "table1.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print("\n".join(lines))

    minutes_axis = AXIS_LABELS["minutes"] if timing else "wall minutes (shared cores)"
    overview(rows, out, plt, minutes_label=minutes_axis, anchors=anchors)
    # the paper's systems, then variants of them (<system>+<tag>); ablations and sweeps have their own figures
    main_systems = [s for s in systems if s.split("+")[0] in ORDER]
    figure_sets = [
        ("gradient_steps", main_systems, "Figure 1: score against gradient steps", "figure1_score_vs_gradient_steps.png"),
        ("env_steps", main_systems, "Score against env steps", "score_vs_env_steps.png"),
        ("minutes", main_systems, "Score against minutes", "score_vs_minutes.png"),
    ]
    sweep = [s for s in ["droq_utd2", "droq_utd3", "droq_utd9", "droq", "speq"] if s in systems]
    if len(sweep) > 2:
        figure_sets.append(("env_steps", sweep, "Figure 4: DroQ UTD sweep against SPEQ", "figure4_droq_utd_sweep.png"))
    ablations = [
        s for s in ["sac", "speq", "speq_no_dropout", "speq_ensemble", "speq_policy_too", "speq_policy_only"] if s in systems
    ]
    if any(s.startswith("speq_") for s in ablations):
        figure_sets.append(("env_steps", ablations, "Ablations", "ablations.png"))
    for x_key, selected, title, filename in figure_sets:
        x_label = minutes_axis if x_key == "minutes" else AXIS_LABELS[x_key]
        curves(plt, main_rows, x_key, selected, title, figures / filename, x_label, budget=False)
    if budget_rows:
        budget_systems = sorted({r["system"] for r in budget_rows}, key=system_rank)
        title = "Figure 3: all systems at SPEQ's gradient budget"
        path = figures / "figure3_equal_budget.png"
        curves(plt, budget_rows, "gradient_steps", budget_systems, title, path, AXIS_LABELS["gradient_steps"], budget=True)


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

    spec = PRESETS.get(name.split("__")[0].split("+")[0])
    if spec is None:
        return "not recorded (a system this version has no preset for)"
    kwargs, dropout = spec.kwargs, spec.policy_kwargs.get("dropout_rate", 1.0 if spec.env_dropout else 0.01)
    phases = kwargs.get("stabilization_freq", 1) != 0
    compiled_online = int(kwargs.get("gradient_steps", 1)) * int(kwargs.get("sample_reuse", 1)) > 1
    if spec.algo == "speq" and dropout > 0 and (phases or compiled_online):
        return "not recorded: made before the mask fix, which changes it"
    return "not recorded: untouched by the mask fix (no phases, no compiled online loss, or no dropout)"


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


def phase_table(out: Path) -> list[str]:
    """Per system and env: phases, the updates they made, how many stopped early, validation's share of phase time."""
    by_key: dict[tuple[str, str], list[list[dict]]] = {}
    for (system, env, _), phase_rows in load_phases(out).items():
        by_key.setdefault((system, env), []).append(phase_rows)
    if not by_key:
        return []
    lines = [
        "",
        "Stabilization phases, per run (mean over seeds; validation share = time validating / phase time; "
        "'-': not recorded by runs made before the column existed):",
        "",
    ]
    lines += [
        "| system | env | runs | phases | phase updates | per phase | stopped early | phase minutes | validation share |"
    ]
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


def log_x(ax: Any) -> None:
    """A log x axis, where a line has a point above 0 (runs that made no update yet have none: the axis stays linear)."""
    if any(np.size(line.get_xdata()) and np.max(line.get_xdata()) > 0 for line in ax.lines):
        ax.set_xscale("log")


def std_or_none(values: np.ndarray) -> np.ndarray | None:
    """Error bars over seeds (rows): the sample std, none for one seed."""
    return values.std(0, ddof=1) if len(values) > 1 else None


def parse_overrides(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """
    ``["key=value", ...]`` to constructor (``--set``) or ``gym.make`` (``--env-set``) arguments: a value is a
    Python literal, a ``dict(k=literal, ...)`` or a bare word (a string); the keys the harness sets itself are
    refused.
    """
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise SystemExit(f"{flag}: expected KEY=VALUE with KEY a parameter name, got {pair!r}")
        if key in HARNESS_KEYS and flag == "--set":
            raise SystemExit(f"--set {key}: the harness sets {key} itself ({HARNESS_KEYS[key]})")
        try:
            overrides[key] = literal(value)
        except (ValueError, SyntaxError):
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", value):
                raise SystemExit(
                    f"{flag} {key}: {value!r} is not a Python literal, a dict(...) of literals or a word"
                ) from None
            overrides[key] = value
    return overrides


def literal(text: str) -> Any:
    """A Python literal, or ``dict(key=literal, ...)`` as the policy_kwargs of RL Zoo's YAML write it."""
    node = ast.parse(text, mode="eval").body
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords if kw.arg is not None}
    return ast.literal_eval(node)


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


def check_jobs(jobs: list[tuple[str, str, int]], args: dict) -> None:
    """
    Refuse, before any run starts, what would fail or mislead later: a preset that rejects an
    override, and a finished or checkpointed run whose recorded settings differ from these.
    """
    import gymnasium as gym

    from sb3_speq.presets import make_model

    for env_id in sorted({e for _, e, _ in jobs}):
        try:
            gym.spec(env_id)
        except gym.error.Error as error:
            raise SystemExit(f"--envs {env_id}: {error}") from None
    for system, env_id in sorted({(s, e) for s, e, _ in jobs}):
        try:  # every check the constructor runs: the model built as the run will build it (its buffer left unwritten)
            make_model(system, env_id, scale=args["scale"], seed=0, device="cpu", **args["overrides"])
        except (TypeError, ValueError) as error:
            raise SystemExit(f"--systems {system} --envs {env_id}: {error}") from None
    for env_id in sorted({e for _, e, _ in jobs}) if args.get("env_kwargs") else []:
        try:
            gym.make(env_id, **args["env_kwargs"]).close()
        except (TypeError, ValueError, gym.error.Error) as error:
            raise SystemExit(f"--env-set for {env_id}: {error}") from None
    for system, env_id, seed in jobs:
        name, wanted = run_name(system, env_id, seed, args), run_settings(system, args)
        out = Path(args["out"])
        for where in (out / "runs" / f"{name}.json", out / "checkpoints" / name / "state.json"):
            if where.exists():
                recorded = json.loads(where.read_text())
                recorded = recorded.get("settings", wanted) if where.name == "state.json" else recorded
                changed = settings_changed(recorded, wanted)
                if changed:
                    raise SystemExit(
                        f"{name}: {where} was made with other settings (recorded, now): {changed}. "
                        "Give the variant another --tag, or another --out, or delete the old run"
                    )


def build_parser() -> argparse.ArgumentParser:
    """The command line: ``run``, ``report`` and ``status``."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate (skips finished runs)")
    run.add_argument("--envs", nargs="+", default=["Hopper-v5"])
    run.add_argument("--systems", nargs="+", default=["sac", "droq", "speq"])
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument("--steps", type=int, default=300_000, help="env steps per run")
    run.add_argument("--scale", type=float, default=1.0, help="shrinks random steps, F, N and the eval interval")
    run.add_argument("--budget-of", default=None, help="stop every run at this system's gradient budget (Figure 3)")
    run.add_argument("--eval-episodes", type=int, default=10)
    run.add_argument("--eval-every", type=int, default=None, help="env steps between evaluations (default 1,000 x scale)")
    run.add_argument("--workers", type=int, default=1)
    run.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    run.add_argument("--device", default="cpu")
    run.add_argument(
        "--no-checkpoint",
        dest="checkpoint",
        action="store_false",
        help="do not save <out>/checkpoints/<run>/ at each evaluation (by default an interrupted run continues from it)",
    )
    run.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="constructor arguments that win over every preset's (Python literals, e.g. "
        "'early_stopping=dict(min_steps=35000)', merged into the preset's dict); needs --tag; a run resumes or "
        "is skipped only with the settings it was made with",
    )
    run.add_argument(
        "--env-set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        dest="env_kwargs",
        help="gym.make arguments for training and evaluation (e.g. include_cfrc_ext_in_observation=False); needs --tag",
    )
    run.add_argument("--tag", default="", help="names the --set / --env-set variant: its runs are <system>+<tag>")
    run.add_argument(
        "--save-model",
        default=None,
        metavar="DIR",
        help="save each run's final model as DIR/<run>.zip (SB3's save: load it with SPEQ.load or SAC.load)",
    )
    run.add_argument("--out", default="benchmarks/results/reproduce")
    run.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run each (system, env, seed) as a Ray task on the cluster at ADDRESS ('auto', a head's host:port or "
        "ray://host:port), --threads CPUs each; the results are written into --out here",
    )
    run.add_argument("--ray-retries", type=int, default=3, help="with --ray: times a failed task is tried again")
    rep = sub.add_parser("report", help="Table 1, figures and aggregate metrics from finished runs")
    rep.add_argument("--out", default="benchmarks/results/reproduce")
    rep.add_argument(
        "--anchors",
        type=Path,
        default=None,
        help="published curves of other code (benchmarks/anchors/simbav2_archive_v4_300k.csv): reference bands in the "
        "per-env figures and a reference table",
    )
    rep.add_argument(
        "--minutes",
        type=Path,
        default=None,
        help="minutes.json of benchmarks/end_to_end.py: minutes measured alike for every system (default: the runs' "
        "own wall clocks)",
    )
    stat = sub.add_parser("status", help="how far every run under --out has got: done, or in progress (checkpointed)")
    stat.add_argument("--out", default="benchmarks/results/reproduce")
    stat.add_argument(
        "--export",
        type=Path,
        default=None,
        metavar="DIR",
        help="write each run in progress's evaluations so far as DIR/<run>.csv (not into --out/runs: a run there is done)",
    )
    return parser


def main() -> None:
    parser = build_parser()
    args = parser.parse_args()
    out = Path(args.out)
    if args.command == "status":
        if not out.is_dir():
            parser.error(f"--out: no folder {out}")
        print("\n".join(status(out, args.export)))
        return
    if args.command == "report":
        if args.minutes is not None and not args.minutes.is_file():
            parser.error(f"--minutes: no file {args.minutes} (benchmarks/end_to_end.py writes minutes.json)")
        if args.anchors is not None and not args.anchors.is_file():
            parser.error(f"--anchors: no file {args.anchors}")
        report(out, args.minutes, args.anchors)
        return
    counts = {
        "--steps": args.steps,
        "--eval-episodes": args.eval_episodes,
        "--workers": args.workers,
        "--threads": args.threads,
        "--eval-every": 1 if args.eval_every is None else args.eval_every,
    }
    for flag, value in counts.items():
        if value < 1:
            parser.error(f"{flag} must be at least 1, got {value}")
    if args.ray_retries < 0:
        parser.error(f"--ray-retries must be at least 0, got {args.ray_retries}")
    if any(seed < 0 for seed in args.seeds):
        parser.error(f"--seeds must be integers >= 0, got {args.seeds}")
    from sb3_speq.presets import PRESETS

    unknown = [s for s in args.systems if s not in PRESETS]
    if unknown:
        raise SystemExit(f"--systems: unknown {unknown}; choose from {sorted(PRESETS)}")
    if args.save_model is not None and Path(args.save_model).exists() and not Path(args.save_model).is_dir():
        parser.error(f"--save-model: {args.save_model} is a file, not a folder")
    if args.budget_of is not None and args.budget_of not in PRESETS:
        parser.error(f"--budget-of: unknown system {args.budget_of!r}; choose from {sorted(PRESETS)}")
    overrides, env_kwargs = parse_overrides(args.overrides), parse_overrides(args.env_kwargs, "--env-set")
    if (overrides or env_kwargs or args.tag) and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        flag = "--set" if overrides else "--env-set"
        need = f"{flag} needs a --tag" if (overrides or env_kwargs) and not args.tag else "--tag"
        raise SystemExit(f"{need}: letters, digits, '_', '.' or '-' to name the variant, got {args.tag!r}")
    settings = vars(args) | {"out": str(out), "overrides": overrides, "env_kwargs": env_kwargs}
    jobs = [(s, e, seed) for seed in args.seeds for e in args.envs for s in args.systems]
    check_jobs(jobs, settings)
    if args.checkpoint:
        checkpoint_on_signal()  # a SIGUSR1 meant for the workers does not end their parent
    if args.ray is not None:
        failed = run_on_ray(jobs, settings)
        if failed:
            raise SystemExit(f"{failed} run(s) failed on every attempt")
    elif args.workers <= 1:
        for job in jobs:
            print(run_one(*job, settings), flush=True)
    else:
        with ProcessPoolExecutor(args.workers) as pool:
            for message in pool.map(run_one, *zip(*jobs), [settings] * len(jobs)):
                print(message, flush=True)


if __name__ == "__main__":
    main()
