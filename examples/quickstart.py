"""
Quick start: train SPEQ for a short run with a progress bar, then evaluate it.

    python examples/quickstart.py                      # Pendulum-v1, 6,000 steps, a few minutes on 2 CPU cores
    python examples/quickstart.py --env Hopper-v5 --steps 30000 --freq 10000 --n-updates 75000
"""

from __future__ import annotations

import argparse

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_speq import SPEQ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1", help="Gymnasium environment id")
    parser.add_argument("--steps", type=int, default=6_000, help="env steps to train for")
    parser.add_argument("--freq", type=int, default=1_000, help="F: env steps between stabilization phases")
    parser.add_argument("--n-updates", type=int, default=3_000, help="N: critic updates per phase")
    parser.add_argument("--learning-starts", type=int, default=500, help="random-action steps before learning")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default=None, help="save the trained model to this path")
    args = parser.parse_args()

    model = SPEQ(
        "MlpPolicy",
        args.env,
        stabilization_freq=args.freq,
        stabilization_steps=args.n_updates,
        learning_starts=args.learning_starts,
        seed=args.seed,
        verbose=1,
    )
    model.learn(args.steps, progress_bar=True)
    mean_return, std_return = evaluate_policy(
        model, gym.make(args.env), n_eval_episodes=args.eval_episodes, deterministic=True
    )
    print(
        f"{args.env}: mean return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes "
        f"after {model.num_timesteps} env steps, {model.n_stabilization_phases} stabilization phases, "
        f"{model.total_gradient_steps} gradient steps"
    )
    if args.save:
        model.save(args.save)


if __name__ == "__main__":
    main()
