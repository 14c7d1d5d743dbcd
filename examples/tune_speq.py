"""
Compute-aware tuning of SPEQ's F and N: a multi-objective Optuna study that maximises the mean
evaluation return and minimises the gradient steps (or the wall time) spent, then plots the Pareto
front of (F, N) choices.

    python examples/tune_speq.py --env Pendulum-v1 --steps 3000 --trials 20
    python examples/tune_speq.py --env Hopper-v5 --steps 100000 --trials 40 --cost seconds \\
        --storage speq-hopper.log --study-name speq-hopper   # run it in several shells to share the study

Several processes (or machines, with an SQL --storage URL) given the same --storage and --study-name
fill one study.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import optuna
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_speq import SPEQ


def make_storage(storage: str | None) -> optuna.storages.BaseStorage | str | None:
    """A ``.log`` path is a journal file (safe for several local processes); anything else a URL."""
    if storage is not None and storage.endswith(".log"):
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    return storage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--steps", type=int, default=3_000, help="env steps per trial")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--cost", choices=["gradient_steps", "seconds"], default="gradient_steps")
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--freq-range", type=int, nargs=2, default=[250, 3_000], help="F search range (log scale)")
    parser.add_argument("--steps-range", type=int, nargs=2, default=[100, 5_000], help="N search range (log scale)")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--storage", default=None, help="journal .log file or database URL")
    parser.add_argument("--study-name", default=None)
    parser.add_argument("--plot", default="pareto_front.png")
    args = parser.parse_args()

    def objective(trial: optuna.Trial) -> tuple[float, float]:
        model = SPEQ(
            "MlpPolicy",
            args.env,
            learning_starts=args.learning_starts,
            stabilization_freq=trial.suggest_int("stabilization_freq", *args.freq_range, log=True),
            stabilization_steps=trial.suggest_int("stabilization_steps", *args.steps_range, log=True),
            policy_kwargs={"net_arch": [64, 64]},
            seed=trial.number,
        )
        start = time.perf_counter()
        model.learn(args.steps)
        seconds = time.perf_counter() - start
        mean_return, _ = evaluate_policy(model, gym.make(args.env), n_eval_episodes=args.eval_episodes)
        trial.set_user_attr("seconds", seconds)
        trial.set_user_attr("total_gradient_steps", model.total_gradient_steps)
        cost = float(model.total_gradient_steps) if args.cost == "gradient_steps" else seconds
        return float(mean_return), cost

    study = optuna.create_study(
        directions=["maximize", "minimize"],
        storage=make_storage(args.storage),
        study_name=args.study_name,
        load_if_exists=args.study_name is not None,
    )
    study.optimize(objective, n_trials=args.trials)

    print(f"Pareto front (return up, {args.cost} down):")
    for trial in sorted(study.best_trials, key=lambda t: t.values[1]):
        print(
            f"  F={trial.params['stabilization_freq']:>6} N={trial.params['stabilization_steps']:>6} "
            f"return={trial.values[0]:8.1f} {args.cost}={trial.values[1]:.0f}"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    ax.scatter([t.values[1] for t in done], [t.values[0] for t in done], c="lightgray", label="trials")
    front = sorted(study.best_trials, key=lambda t: t.values[1])
    ax.plot([t.values[1] for t in front], [t.values[0] for t in front], "o-", color="tab:red", label="Pareto front")
    for t in front:
        ax.annotate(
            f"F={t.params['stabilization_freq']}\nN={t.params['stabilization_steps']}", (t.values[1], t.values[0]), fontsize=7
        )
    ax.set_xlabel(args.cost.replace("_", " "))
    ax.set_ylabel("mean return")
    ax.set_title(f"SPEQ on {args.env}: return against compute")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    print(f"plot written to {Path(args.plot).resolve()}")


if __name__ == "__main__":
    main()
