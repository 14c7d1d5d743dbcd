"""Training one (system, env, seed): the model, its evaluations and phase records, checkpoints and provenance."""

from __future__ import annotations

import json
import os
import platform
import random
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, cast

import numpy as np

from harness.records import EARLY_STOP_FIELDS, PHASE_FIELDS, run_name, run_settings, settings_changed, write_run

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

    from sb3_speq.common.callbacks import StabilizationCallback
    from sb3_speq.common.phase import PhaseStats
    from sb3_speq.common.stabilization import OfflineStabilization
    from sb3_speq.presets import dry_count, make_model, model_gradient_count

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
    if isinstance(model, OfflineStabilization):  # SPEQ, and SPEQ's phases on CrossQ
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
