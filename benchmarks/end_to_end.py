"""
SPEQ against SB3's SAC on Hopper-v5, wall time per env step, at the paper's ratio of phase updates
to env steps (N/F = 7.5).

    python benchmarks/end_to_end.py                       # 6,000 steps, F = 2,000, N = 15,000
    python benchmarks/end_to_end.py --steps 20000 --freq 10000 --n-updates 75000

Both runs use the same env, seed, thread settings, networks and ``learning_starts``; the SPEQ run
reports its online part (wall time minus phase time) separately, so "online no slower than SAC" and
"whole run at most 2x SAC" can be read off the same table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC

from sb3_speq import SPEQ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=6_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--freq", type=int, default=2_000, help="F")
    parser.add_argument("--n-updates", type=int, default=15_000, help="N (N/F = 7.5 as in the paper)")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default="benchmarks/results/end_to_end.json")
    args = parser.parse_args()
    if args.threads > 0:
        th.set_num_threads(args.threads)
    common = {"learning_starts": args.learning_starts, "seed": 0, "device": args.device}

    start = time.perf_counter()
    SAC("MlpPolicy", gym.make(args.env), **common).learn(args.steps)  # type: ignore[arg-type]
    sac_seconds = time.perf_counter() - start

    phase_seconds = []
    model = SPEQ("MlpPolicy", gym.make(args.env), stabilization_freq=args.freq, stabilization_steps=args.n_updates, **common)
    original = model.stabilize

    def timed_stabilize(n_updates: int, progress_bar: bool = False) -> dict[str, float]:
        stats = original(n_updates, progress_bar=progress_bar)
        phase_seconds.append(stats["seconds"])
        return stats

    model.stabilize = timed_stabilize  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(args.steps)
    speq_seconds = time.perf_counter() - start
    online_seconds = speq_seconds - sum(phase_seconds)

    rows = {
        "sac_ms_per_step": 1e3 * sac_seconds / args.steps,
        "speq_ms_per_step": 1e3 * speq_seconds / args.steps,
        "speq_online_ms_per_step": 1e3 * online_seconds / args.steps,
        "speq_over_sac": speq_seconds / sac_seconds,
        "speq_online_over_sac": online_seconds / sac_seconds,
        "phases": len(phase_seconds),
        "phase_updates_per_s": args.n_updates * len(phase_seconds) / max(sum(phase_seconds), 1e-9),
    }
    print(f"{args.env}, {args.steps} env steps, F={args.freq}, N={args.n_updates}, threads={th.get_num_threads()}")
    print("| run | ms / env step | ratio to SAC |")
    print("|---|---|---|")
    print(f"| SB3 SAC | {rows['sac_ms_per_step']:.2f} | 1.00 |")
    print(f"| SPEQ, whole run | {rows['speq_ms_per_step']:.2f} | {rows['speq_over_sac']:.2f} |")
    print(f"| SPEQ, online part | {rows['speq_online_ms_per_step']:.2f} | {rows['speq_online_over_sac']:.2f} |")
    print(f"{rows['phases']} phases at {rows['phase_updates_per_s']:.0f} updates/s")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"args": vars(args), **rows}, indent=2))


if __name__ == "__main__":
    main()
