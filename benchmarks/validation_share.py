"""
Share of an early-stopped phase's time spent validating (docs/adaptive.md): Hopper-v5-sized critics,
10,000 updates checked every 1,000 (patience too large to stop), on a 20k and a 100k buffer of random
transitions; compiled phase, one thread, medians of 3 phases.

    python benchmarks/validation_share.py
"""

from __future__ import annotations

import numpy as np
import torch as th

from sb3_speq import SPEQ


def main() -> None:
    th.set_num_threads(1)
    for n_buf in (20_000, 100_000):
        model = SPEQ(
            "MlpPolicy",
            "Hopper-v5",
            learning_starts=n_buf,
            stabilization_freq=0,
            seed=0,
            early_stopping={"patience": 10**9, "check_freq": 1_000},
            stabilization_compile=True,
            policy_kwargs={"dropout_rate": 1e-4},
        )
        model.learn(n_buf)  # random steps only: fills the buffer
        model.stabilize(300)  # compiles once
        stats = [model.stabilize(10_000) for _ in range(3)]
        shares = [s["val_seconds"] / s["seconds"] for s in stats]
        print(
            f"buffer {n_buf:,}: 10,000 updates, 11 checks, validation share median {np.median(shares):.2%} "
            f"({', '.join(f'{x:.2%}' for x in shares)}); last phase {stats[-1]['seconds']:.1f} s, "
            f"validating {stats[-1]['val_seconds']:.2f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
