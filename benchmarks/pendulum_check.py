"""
SAC against SPEQ on Pendulum-v1 at the learning test's settings: prints one line per run.

    python benchmarks/pendulum_check.py --algo speq --seed 0
    python benchmarks/pendulum_check.py --algo sac --seed 0
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_speq import SPEQ


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--algo", choices=["sac", "speq"], default="speq")
    parser.add_argument("--steps", type=int, default=3_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--freq", type=int, default=500, help="F")
    parser.add_argument("--n-updates", type=int, default=1_500, help="N")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    kwargs = {"learning_starts": 500, "seed": args.seed, "policy_kwargs": {"net_arch": [64, 64]}}
    start = time.perf_counter()
    if args.algo == "sac":
        model = SAC("MlpPolicy", "Pendulum-v1", **kwargs)
    else:
        model = SPEQ("MlpPolicy", "Pendulum-v1", stabilization_freq=args.freq, stabilization_steps=args.n_updates, **kwargs)
    model.learn(args.steps)
    mean, std = evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=10, deterministic=True)
    print(
        f"algo={args.algo} steps={args.steps} seed={args.seed} F={args.freq} N={args.n_updates} "
        f"mean_return={mean:.1f} std={std:.1f} seconds={time.perf_counter() - start:.1f}"
    )


if __name__ == "__main__":
    main()
