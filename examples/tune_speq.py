"""
Compute-aware tuning of SPEQ's F and N: a multi-objective Optuna study that maximises the mean
evaluation return and minimises the gradient steps (or the wall time) spent, then plots the Pareto
front of (F, N) choices.

    python examples/tune_speq.py --env Pendulum-v1 --steps 3000 --trials 20
    python examples/tune_speq.py --env Pendulum-v1 --steps 3000 --trials 12 --early-stopping both
    python examples/tune_speq.py --env Hopper-v5 --steps 100000 --trials 40 --cost seconds \\
        --storage speq-hopper.log --study-name speq-hopper   # run it in several shells to share the study

Several processes (or machines, with an SQL --storage URL) given the same --storage and --study-name
fill one study, and ``--trials`` is the study's total: a study resumed from its storage runs only the
trials it still lacks (counting completed ones), so an interrupted run continues with the same command.
``--early-stopping on`` also searches the patience and ``tolerance`` of adaptive
phases (the convergence rule, ``early_stopping``; N becomes the maximum); ``both`` runs a fixed-N study and an
early-stopping study with the same seeds and draws both Pareto fronts in one figure.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import optuna
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_speq import SPEQ
from sb3_speq.zoo.storage import HEARTBEAT_INTERVAL, StorageError, open_storage, open_study


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--steps", type=int, default=3_000, help="env steps per trial")
    parser.add_argument("--trials", type=int, default=20, help="completed trials per study, resumed ones included")
    parser.add_argument("--cost", choices=["gradient_steps", "seconds"], default="gradient_steps")
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--freq-range", type=int, nargs=2, default=[250, 3_000], help="F search range (log scale)")
    parser.add_argument("--steps-range", type=int, nargs=2, default=[100, 5_000], help="N search range (log scale)")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--storage", default=None, help="journal .log file or database URL")
    parser.add_argument("--study-name", default=None, help="default with --storage: speq-<env>")
    parser.add_argument(
        "--heartbeat",
        type=int,
        default=HEARTBEAT_INTERVAL,
        help="database storage: seconds between heartbeats; a killed worker's trial fails after two missed ones "
        "and is retried (0: off)",
    )
    parser.add_argument("--plot", default="pareto_front.png")
    parser.add_argument("--early-stopping", choices=["off", "on", "both"], default="off")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if args.eval_episodes < 1:
        parser.error(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    if args.learning_starts < 0:
        parser.error(f"--learning-starts must be >= 0, got {args.learning_starts}")
    if args.heartbeat < 0:
        parser.error(f"--heartbeat must be >= 0 seconds (0: off), got {args.heartbeat}")
    for flag, (low, high) in (("--freq-range", args.freq_range), ("--steps-range", args.steps_range)):
        if not 1 <= low <= high:
            parser.error(f"{flag} must be LOW HIGH with 1 <= LOW <= HIGH (a log-scale range), got {low} {high}")
    if args.steps <= args.learning_starts:
        parser.error(
            f"--steps ({args.steps}) must exceed --learning-starts ({args.learning_starts}): trials would make no update"
        )
    if args.storage is not None and args.study_name is None:
        # a fixed name, so that the same command resumes its study instead of starting a new one
        args.study_name = f"speq-{args.env}"
        print(f"--study-name not given: using {args.study_name!r} in {args.storage}")

    def objective(trial: optuna.Trial, adaptive: bool) -> tuple[float, float]:
        n_max = trial.suggest_int("stabilization_steps", *args.steps_range, log=True)
        early: dict = {}
        if adaptive:
            early["early_stopping"] = {
                "patience": trial.suggest_int("early_stopping.patience", max(n_max // 20, 1), n_max, log=True),
                "tolerance": trial.suggest_float("early_stopping.tolerance", 0.003, 0.05, log=True),
                "check_freq": max(n_max // 20, 1),
            }
        model = SPEQ(
            "MlpPolicy",
            args.env,
            learning_starts=args.learning_starts,
            stabilization_freq=trial.suggest_int("stabilization_freq", *args.freq_range, log=True),
            stabilization_steps=n_max,
            policy_kwargs={"net_arch": [64, 64]},
            seed=trial.number,
            **early,
        )
        start = time.perf_counter()
        model.learn(args.steps)
        seconds = time.perf_counter() - start
        mean_return, _ = evaluate_policy(model, gym.make(args.env), n_eval_episodes=args.eval_episodes)
        trial.set_user_attr("seconds", seconds)
        trial.set_user_attr("total_gradient_steps", model.total_gradient_steps)
        cost = float(model.total_gradient_steps) if args.cost == "gradient_steps" else seconds
        return float(mean_return), cost

    # checked before any trial: a bad URL, a server that is down or refuses the password
    try:
        storage = None if args.storage is None else open_storage(args.storage, heartbeat_interval=args.heartbeat or None)
    except StorageError as error:
        parser.error(str(error))
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.early_stopping]
    studies = {}
    for adaptive in modes:
        name = None if args.study_name is None else args.study_name + ("-early-stopping" if adaptive else "")
        if args.storage is None:
            study = optuna.create_study(directions=["maximize", "minimize"])
        else:
            assert name is not None and storage is not None
            try:
                study = open_study(storage, name, directions=["maximize", "minimize"])
            except StorageError as error:
                parser.error(str(error))
        complete = (optuna.trial.TrialState.COMPLETE,)
        missing = max(0, args.trials - len(study.get_trials(deepcopy=False, states=complete)))
        study.optimize(
            lambda trial, adaptive=adaptive: objective(trial, adaptive),
            n_trials=missing,
            # other processes filling the same study count too
            callbacks=[optuna.study.MaxTrialsCallback(args.trials, states=complete)],
        )
        studies["early stopping" if adaptive else "fixed N"] = study

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for index, (label, study) in enumerate(studies.items()):
        print(f"Pareto front, {label} (return up, {args.cost} down):")
        front = sorted(study.best_trials, key=lambda t: t.values[1])
        for trial in front:
            patience = trial.params.get("early_stopping.patience")
            extra = f" patience={patience}" if patience is not None else ""
            print(
                f"  F={trial.params['stabilization_freq']:>6} N={trial.params['stabilization_steps']:>6}{extra} "
                f"return={trial.values[0]:8.1f} {args.cost}={trial.values[1]:.0f}"
            )
        done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
        color = f"C{3 if index == 0 else 0}"
        ax.scatter([t.values[1] for t in done], [t.values[0] for t in done], c=color, alpha=0.25, s=14)
        ax.plot([t.values[1] for t in front], [t.values[0] for t in front], "o-", color=color, label=f"Pareto front, {label}")
        for t in front:
            ax.annotate(
                f"F={t.params['stabilization_freq']}\nN={t.params['stabilization_steps']}",
                (t.values[1], t.values[0]),
                fontsize=6,
                color=color,
            )
    ax.set_xlabel(
        args.cost.replace("_", " ") + (" (each network update counted once)" if args.cost == "gradient_steps" else "")
    )
    ax.set_ylabel(f"mean return ({args.eval_episodes} episodes)")
    ax.set_title(
        f"SPEQ on {args.env}, {args.steps:,} env steps:\nreturn against compute ({args.trials} trials each)", fontsize=10
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    print(f"plot written to {Path(args.plot).resolve()}")


if __name__ == "__main__":
    main()
