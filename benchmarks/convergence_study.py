"""
The offline study behind the convergence rule (docs/adaptive.md, "Phases that stop when the critics
have converged"), on checkpoints of SPEQ runs taken just before a phase:

    # SPEQ with the paper's settings (the speq preset), saved with its buffer at each --at, before
    # that step's phase (resumes from the last checkpoint it wrote)
    python benchmarks/convergence_study.py checkpoints --env Hopper-v5 --at 20000 50000 90000 \\
        --out benchmarks/results/convergence_study

    # for one checkpoint: the candidate signals every --check-freq updates into a 75k phase, and
    # where the rule would stop for each --tolerances; the critics are saved after each --n updates
    python benchmarks/convergence_study.py signals --env Hopper-v5 --at 20000 --n 10000 25000 50000 75000 --out ...

    # for one checkpoint: from the critics after each N updates of that phase, 5,000 online env
    # steps and an evaluation of 10 episodes, three times with seeds 0, 1, 2 (--repeats; a phase of
    # N is the first N updates of a phase of 75k)
    python benchmarks/convergence_study.py returns --env Hopper-v5 --at 20000 --n 10000 25000 50000 75000 --out ...

    python benchmarks/convergence_study.py report --out ...   # tables and figures

Each command writes a JSON file per checkpoint into ``--out`` and skips what is there. The signals:
the relative change of the critics' values on a fixed probe batch of the buffer between two checks
(the rule's, ``sb3_speq.common.early_stopping.ConvergenceCheck``) and against the values ``--lags``
checks earlier (a drift that the critics' update-to-update jitter hides), the Q-bias against the Monte-Carlo
return (``sb3_speq.common.diagnostics.q_bias``) and the windowed training loss (the mean loss of each
block of ``--check-freq`` updates).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, cast

import numpy as np


def checkpoint_name(env_id: str, at: int, seed: int) -> str:
    return f"{env_id}__{seed}__{at}"


def make_checkpoints(args: argparse.Namespace) -> None:
    """Train SPEQ (the ``speq`` preset) and save it with its buffer at each ``--at``, before that step's phase."""
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_speq import SPEQ
    from sb3_speq.presets import make_model

    folder = Path(args.out) / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    wanted = sorted(args.at)

    class SaveAt(BaseCallback):
        """Saves in ``on_step``, before the step's transition and phase (as SB3's ``CheckpointCallback``)."""

        def _on_step(self) -> bool:
            if self.num_timesteps in wanted:
                save(cast(SPEQ, self.model), folder / checkpoint_name(args.env, self.num_timesteps, args.seed))
                # after the last one, stop before its step's phase: that phase is the study's to run
                return self.num_timesteps < wanted[-1]
            elif self.num_timesteps % args.every == 0:  # where an interrupted run resumes
                save(cast(SPEQ, self.model), folder / f"{args.env}__{args.seed}__latest")
            return True

    def save(model: SPEQ, path: Path) -> None:
        model.save_replay_buffer(f"{path}_buffer")  # first: a checkpoint counts once its model file exists
        model.save(path)
        print(f"saved {path} at {model.num_timesteps} after {time.perf_counter() - started:.0f} s", flush=True)

    started = time.perf_counter()
    saved = [folder / checkpoint_name(args.env, at, args.seed) for at in wanted]
    saved = [path for path in [*saved, folder / f"{args.env}__{args.seed}__latest"] if Path(f"{path}.zip").exists()]
    if saved:
        path = max(saved, key=lambda path: SPEQ.load(path).num_timesteps)
        model = SPEQ.load(path, env=gym.make(args.env))
        model.load_replay_buffer(f"{path}_buffer")
        print(f"resumed from {path} at {model.num_timesteps}", flush=True)
    else:
        model = cast(SPEQ, make_model("speq", args.env, scale=args.scale, seed=args.seed))
    if model.num_timesteps < wanted[-1]:
        model.learn(wanted[-1] - model.num_timesteps, callback=SaveAt(), reset_num_timesteps=False)


def load(args: argparse.Namespace, at: int, **overrides: Any) -> Any:
    """The checkpoint at ``at`` with its buffer; its owed phase is the study's to run."""
    import gymnasium as gym

    from sb3_speq import SPEQ

    path = Path(args.out) / "checkpoints" / checkpoint_name(args.env, at, args.seed)
    model = SPEQ.load(path, env=gym.make(args.env), **overrides)
    model.load_replay_buffer(f"{path}_buffer")
    return model


def probe_values(model: Any, probe: tuple[Any, Any]) -> Any:
    """The critics' mean value (dropout off) on the probe batch, as the convergence rule measures it."""
    import torch as th

    critic = model.critic
    critic.set_training_mode(False)
    with th.no_grad():
        return th.stack(critic(*probe)).mean(dim=0)


def relative_change(history: list[Any], lag: int) -> float:
    """``mean |Q_k - Q_(k-lag)| / mean |Q_k|`` over the probe batch, for the last of ``history``'s checks (NaN: too few)."""
    if len(history) <= lag:
        return float("nan")
    values, earlier = history[-1], history[-1 - lag]
    return float((values - earlier).abs().mean() / values.abs().mean().clamp_min(1e-8))


def partial_path(args: argparse.Namespace, at: int) -> Path:
    """Where ``returns`` keeps the rows of the N it has finished (removed once the whole file is written)."""
    return Path(args.out) / f"returns__{checkpoint_name(args.env, at, args.seed)}.partial.json"


def snapshot_path(args: argparse.Namespace, at: int, n_updates: int) -> Path:
    """The model after ``n_updates`` updates of the phase at checkpoint ``at`` (its buffer is the checkpoint's)."""
    return Path(args.out) / "snapshots" / f"{checkpoint_name(args.env, at, args.seed)}__n{n_updates}"


def signals(args: argparse.Namespace, at: int) -> dict[str, Any]:
    """The candidate signals every ``--check-freq`` updates into a phase of ``--phase`` updates; snapshots at ``--n``."""
    import torch as th
    from stable_baselines3.common.utils import obs_as_tensor

    from sb3_speq.common.buffers import transitions
    from sb3_speq.common.diagnostics import q_bias
    from sb3_speq.common.early_stopping import PROBE_SIZE
    from sb3_speq.speq.losses import COMPILE_MIN_UPDATES

    wrong = [n for n in args.n if n % args.check_freq or n > args.phase]
    if wrong:
        raise SystemExit(f"--n {wrong}: each N must be a multiple of --check-freq {args.check_freq}, at most --phase")
    # the pieces compiled when the whole phase would be ("auto" would run a piece of 1,000 eager)
    model = load(args, at, stabilization_compile=args.phase >= COMPILE_MIN_UPDATES)
    np.random.seed(args.seed)
    th.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    buffer = model.replay_buffer
    pos = rng.integers(0, buffer.size(), size=PROBE_SIZE)
    data = transitions(buffer, pos, np.zeros_like(pos))
    probe = (obs_as_tensor(data["obs"], model.device), th.as_tensor(data["actions"], device=model.device).float())
    history = [probe_values(model, probe)]  # the probe values at every check, for the lagged changes
    nan = float("nan")
    lagged = {f"change_lag{lag}": nan for lag in args.lags}
    rows = [{"updates": 0, "change": nan, **lagged, "q_bias": q_bias(model)["bias"], "loss": nan, "seconds": 0.0}]
    started = time.perf_counter()
    for done in range(args.check_freq, args.phase + 1, args.check_freq):
        stats = model.stabilize(args.check_freq)  # one phase in pieces: the same updates, the same Adam state
        history.append(probe_values(model, probe))
        change = relative_change(history, 1)
        lagged = {f"change_lag{lag}": relative_change(history, lag) for lag in args.lags}
        row = {"updates": done, "change": change, **lagged, "q_bias": stats.q_bias_after, "loss": stats.critic_loss_end}
        rows.append({**row, "seconds": stats.seconds})
        if done in args.n:
            snapshot_path(args, at, done).parent.mkdir(parents=True, exist_ok=True)
            model.save(snapshot_path(args, at, done))
        print(f"{args.env} {at}: {done} updates, change {change:.4g}, Q-bias {stats.q_bias_after:.4g}", flush=True)
    seconds = time.perf_counter() - started
    return {"env": args.env, "at": at, "seed": args.seed, "check_freq": args.check_freq, "rows": rows, "seconds": seconds}


def stop_point(
    rows: list[dict[str, float]], tolerance: float, patience: int, min_steps: int, key: str = "change"
) -> int | None:
    """Where the convergence rule on signal ``key`` stops (``None``: it runs all N), as ConvergenceCheck decides."""
    under_since = None
    last = 0
    for row in rows[1:]:
        step = int(row["updates"])
        under_since = (last if under_since is None else under_since) if row[key] < tolerance else None
        last = step
        if under_since is not None and step >= min_steps and step - under_since >= patience and step < rows[-1]["updates"]:
            return step
    return None


def returns(args: argparse.Namespace, at: int) -> dict[str, Any]:
    """
    For each N: from the critics after N updates (``signals``' snapshot), ``--repeats`` continuations of
    5,000 online env steps and an evaluation of 10 episodes each, seeded ``--seed + repeat``.
    """
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from sb3_speq import SPEQ

    missing = [n for n in args.n if not Path(f"{snapshot_path(args, at, n)}.zip").exists()]
    if missing:
        raise SystemExit(f"no snapshot after {missing} updates at {at}: run signals with --n {' '.join(map(str, args.n))}")
    buffer = Path(args.out) / "checkpoints" / f"{checkpoint_name(args.env, at, args.seed)}_buffer"
    # each N's row is kept as it finishes, so an interrupted run resumes at the next N
    partial = partial_path(args, at)
    kept = json.loads(partial.read_text()) if partial.exists() else []
    results = [row for row in kept if row["n"] in args.n and len(row["returns"]) == args.repeats]
    for n_updates in args.n:
        if any(row["n"] == n_updates for row in results):
            print(f"{args.env} {at}: N = {n_updates} is in {partial}: skipped", flush=True)
            continue
        started = time.perf_counter()
        scores = []
        for repeat in range(args.repeats):
            # F = 0: the checkpoint's owed phase is the one the snapshot made, and none runs in the next 5k
            model = SPEQ.load(snapshot_path(args, at, n_updates), env=gym.make(args.env), stabilization_freq=0)
            model.load_replay_buffer(buffer)
            seed = args.seed + repeat  # per repeat, the same online steps and evaluation starts for every N
            model.set_random_seed(seed)
            model.learn(args.online_steps, reset_num_timesteps=False)
            eval_env = Monitor(gym.make(args.env))
            eval_env.reset(seed=seed)
            result = evaluate_policy(model, eval_env, n_eval_episodes=args.episodes, deterministic=True)
            mean = float(cast(float, result[0]))  # no episode lists were asked for: a plain float
            scores.append(mean)
            print(f"{args.env} {at}: N = {n_updates}, repeat {repeat}: return {mean:.1f}", flush=True)
        std = float(np.std(scores, ddof=1)) if len(scores) > 1 else float("nan")
        seconds = time.perf_counter() - started
        results.append({"n": n_updates, "return": float(np.mean(scores)), "std": std, "returns": scores, "seconds": seconds})
        partial.write_text(json.dumps(results, indent=1))
    results.sort(key=lambda row: args.n.index(row["n"]))
    return {"env": args.env, "at": at, "seed": args.seed, "online_steps": args.online_steps, "rows": results}


def report(args: argparse.Namespace) -> None:
    """Print the tables and draw the figures of the study from its JSON files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    signal_files = sorted(out.glob("signals__*.json"))
    return_files = sorted(path for path in out.glob("returns__*.json") if not path.name.endswith(".partial.json"))
    for path in signal_files:
        data = json.loads(path.read_text())
        rows = data["rows"]
        print(f"\n{data['env']} at {data['at']} env steps: the rule's stop (updates; - = all {rows[-1]['updates']})")
        print("| signal | tolerance | " + " | ".join(f"patience {p:,}" for p in args.patiences) + " |")
        print("|---|---|" + "---|" * len(args.patiences))
        for key in change_keys(rows):
            for tolerance in args.tolerances:
                stops = [stop_point(rows, tolerance, p, args.min_steps, key) for p in args.patiences]
                cells = " | ".join("-" if s is None else f"{s:,}" for s in stops)
                print(f"| {change_label(key, data['check_freq'])} | {tolerance:g} | {cells} |")
    if signal_files:
        fig, axes = plt.subplots(3, len(signal_files), figsize=(4 * len(signal_files), 8), squeeze=False)
        for col, path in enumerate(signal_files):
            data = json.loads(path.read_text())
            updates = [r["updates"] for r in data["rows"]]
            for key in change_keys(data["rows"]):
                label = change_label(key, data["check_freq"])
                axes[0][col].plot(updates, [r[key] for r in data["rows"]], label=label)
            axes[0][col].set_ylabel("relative change of the probe values")
            axes[0][col].set_yscale("log")
            axes[0][col].legend(fontsize=7)
            for row, key in ((1, "q_bias"), (2, "loss")):
                axes[row][col].plot(updates, [r[key] for r in data["rows"]])
                axes[row][col].set_ylabel(key)
            axes[0][col].set_title(f"{data['env']} at {data['at']:,}")
            axes[2][col].set_xlabel("updates into the phase")
        fig.tight_layout()
        fig.savefig(out / "signals.png", dpi=100)
    if return_files:
        fig, ax = plt.subplots(figsize=(6, 4))
        print("\n| env | checkpoint | " + " | ".join(f"N = {n:,}" for n in args.n) + " |")
        print("|---|---|" + "---|" * len(args.n))
        for path in return_files:
            data = json.loads(path.read_text())
            by_n = {r["n"]: r for r in data["rows"]}
            label = f"{data['env']} {data['at']:,}"
            stds = [r["std"] if "returns" in r else 0.0 for r in by_n.values()]
            ax.errorbar(list(by_n), [r["return"] for r in by_n.values()], yerr=stds, marker="o", capsize=3, label=label)
            by_column = [return_cell(by_n[n]) if n in by_n else "" for n in args.n]
            print(f"| {data['env']} | {data['at']:,} | " + " | ".join(by_column) + " |")
        ax.set_xlabel("N (updates of the phase)")
        ax.set_ylabel(f"return after {json.loads(return_files[0].read_text())['online_steps']:,} more env steps")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "returns.png", dpi=100)
    choice(args, signal_files, return_files)


def plateau(rows: list[dict[str, Any]]) -> int:
    """The N where the return stops improving: the smallest N whose mean is within one sample std of the best
    N's mean (the best N itself where its std is unknown)."""
    best = max(rows, key=lambda r: r["return"])
    margin = best["std"] if np.isfinite(best.get("std", float("nan"))) else 0.0
    return min(r["n"] for r in rows if r["return"] >= best["return"] - margin)


def choice(args: argparse.Namespace, signal_files: list[Path], return_files: list[Path]) -> None:
    """
    The rule's settings the study supports: of every (signal, tolerance, patience), those that stop at or after
    the return's plateau at every checkpoint with both signals and returns, by their mean stop (a phase the rule
    does not stop runs all of its updates).
    """
    studied = []
    for path in signal_files:
        twin = path.with_name(path.name.replace("signals__", "returns__", 1))
        if twin in return_files:
            studied.append((json.loads(path.read_text()), plateau(json.loads(twin.read_text())["rows"])))
    if not studied:
        return
    names = ", ".join(f"{data['env']} {data['at']:,} (plateau {n:,})" for data, n in studied)
    print(f"\nSettings that stop at or after the return's plateau at every checkpoint: {names}")
    print("(plateau: the smallest N whose mean return is within one sample std of the best N's; by mean stop)")
    print("| signal | tolerance | patience | " + " | ".join(f"{d['env']} {d['at']:,}" for d, _ in studied) + " | mean |")
    print("|---|---|---|" + "---|" * (len(studied) + 1))
    candidates = []
    for key in change_keys(studied[0][0]["rows"]):
        for tolerance in args.tolerances:
            for patience in args.patiences:
                stops = [stop_point(d["rows"], tolerance, patience, args.min_steps, key) for d, _ in studied]
                updates = [d["rows"][-1]["updates"] if s is None else s for (d, _), s in zip(studied, stops)]
                if all(u >= n for u, (_, n) in zip(updates, studied)):
                    candidates.append((float(np.mean(updates)), key, tolerance, patience, updates))
    for mean, key, tolerance, patience, updates in sorted(candidates)[: args.top]:
        label = change_label(key, studied[0][0]["check_freq"])
        cells = " | ".join(f"{u:,}" for u in updates)
        print(f"| {label} | {tolerance:g} | {patience:,} | {cells} | {mean:,.0f} |")
    # the control a rule must beat: the fixed N that reaches every checkpoint's plateau
    fixed = max(n for _, n in studied)
    print(f"| fixed N (no rule) | | | {' | '.join(f'{fixed:,}' for _ in studied)} | {fixed:,} |")


def return_cell(row: dict[str, Any]) -> str:
    """``mean +- std (each repeat's return)``: the std over the repeats, ddof = 1."""
    scores = row.get("returns", [row["return"]])  # files written before --repeats: one continuation
    each = ", ".join(f"{value:.0f}" for value in scores)
    return f"{row['return']:.0f} ({each})" if len(scores) == 1 else f"{row['return']:.0f} +- {row['std']:.0f} ({each})"


def change_keys(rows: list[dict[str, float]]) -> list[str]:
    """The change signals a signals file recorded: against the last check, then each lag."""
    return [key for key in rows[0] if key.startswith("change")]


def change_label(key: str, check_freq: int) -> str:
    """``change_lag10`` with checks every 1,000 updates: ``change over 10,000``."""
    lag = int(key.removeprefix("change_lag")) if key != "change" else 1
    return f"change over {lag * check_freq:,}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["checkpoints", "signals", "returns", "report"])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--at", type=int, nargs="+", default=[20_000, 50_000, 90_000], help="checkpoints' env steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/convergence_study")
    parser.add_argument("--phase", type=int, default=75_000, help="signals: the phase's updates")
    parser.add_argument("--check-freq", type=int, default=1_000, help="signals: updates between two checks")
    parser.add_argument(
        "--lags", type=int, nargs="+", default=[5, 10, 20], help="signals: also the change against this many checks back"
    )
    parser.add_argument(
        "--n",
        type=int,
        nargs="+",
        default=[10_000, 25_000, 50_000, 75_000],
        help="signals: where to save the critics; returns: the N",
    )
    parser.add_argument("--online-steps", type=int, default=5_000, help="returns: env steps after the phase")
    parser.add_argument("--episodes", type=int, default=10, help="returns: evaluation episodes")
    parser.add_argument("--repeats", type=int, default=3, help="returns: continuations per N, seeds --seed, --seed + 1, ...")
    parser.add_argument("--tolerances", type=float, nargs="+", default=[0.003, 0.005, 0.01, 0.02], help="report")
    parser.add_argument("--patiences", type=int, nargs="+", default=[2_000, 5_000, 10_000], help="report")
    parser.add_argument("--min-steps", type=int, default=0, help="report: the rule's warm-up")
    parser.add_argument("--top", type=int, default=10, help="report: the settings listed, fewest updates first")
    parser.add_argument("--scale", type=float, default=1.0, help="checkpoints: shrinks random steps, F and N (tests)")
    parser.add_argument("--every", type=int, default=5_000, help="checkpoints: env steps between two resumable saves")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    import torch as th

    th.set_num_threads(args.threads)
    if args.command == "checkpoints":
        make_checkpoints(args)
    elif args.command == "report":
        report(args)
    else:
        for at in args.at:
            path = Path(args.out) / f"{args.command}__{args.env}__{args.seed}__{at}.json"
            if path.exists():
                print(f"{path} is there: skipped")
                continue
            result = signals(args, at) if args.command == "signals" else returns(args, at)
            path.write_text(json.dumps(result, indent=1))
            partial_path(args, at).unlink(missing_ok=True)
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
