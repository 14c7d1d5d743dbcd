"""
Share of an adaptive phase's time spent on the convergence rule's checks (docs/adaptive.md): Hopper-v5-sized
critics, 10,000 updates checked every 1,000 (a tolerance never reached: no stop), on a 20k and a 100k buffer
of random transitions; compiled phase, one thread, medians of 3 phases.

    python benchmarks/check_share.py
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th

from sb3_speq import SPEQ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--buffers", type=int, nargs="+", default=[20_000, 100_000], help="buffer sizes")
    parser.add_argument("--updates", type=int, default=10_000, help="updates per phase")
    parser.add_argument("--repeats", type=int, default=3, help="phases per buffer (the median is printed)")
    args = parser.parse_args()
    th.set_num_threads(1)
    # a tolerance the change never gets under: the rule checks all through the phase
    rule = {"tolerance": 1e-12}
    for n_buf in args.buffers:
        model = SPEQ(
            "MlpPolicy",
            "Hopper-v5",
            learning_starts=n_buf,
            stabilization_freq=0,
            seed=0,
            early_stopping={"patience": 10**9, "check_freq": 1_000, **rule},
            stabilization_compile=True,
            policy_kwargs={"dropout_rate": 1e-4},
        )
        model.learn(n_buf)  # random steps only: fills the buffer
        model.stabilize(300)  # compiles once
        stats = [model.stabilize(args.updates) for _ in range(args.repeats)]
        shares = [s["val_seconds"] / s["seconds"] for s in stats]
        print(
            f"buffer {n_buf:,}: {args.updates:,} updates, {stats[-1]['val_checks']:.0f} checks, "
            f"share of the phase's time median {np.median(shares):.2%} ({', '.join(f'{x:.2%}' for x in shares)}); "
            f"last phase {stats[-1]['seconds']:.1f} s, checking {stats[-1]['val_seconds']:.2f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
