"""
Fixed-seed eager runs whose every number is recorded (``tests/data/fixed_seed_reference.npz``), so
that a change meant to move code and not numbers can be checked bit for bit on the kernels that recorded
them, and within a tolerance on any others (``tests/test_fixed_seed_reference.py``).

    python -m tests.fixed_seed_reference   # rewrite the reference (only when numbers are meant to change)
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_speq import SPEQ, PhaseStats, StabilizationCallback

REFERENCE = Path(__file__).parent / "data" / "fixed_seed_reference.npz"
#: statistics that measure time, not numbers
TIMING_KEYS = ("seconds", "updates_per_second", "val_seconds")
#: the runs: Pendulum-v1, 2,000 env steps, phases at 1,000 and 2,000, with and without early stopping; and
#: the tolerance twin's updates on a fixed buffer (:func:`fixed_buffer_run`)
CASES: dict[str, dict[str, Any]] = {
    "fixed_n": {},
    "early_stopping": {"early_stopping": {"patience": 60, "check_freq": 20, "min_steps": 40, "tolerance": 0.02}},
    "fixed_buffer": {},
}


def platform() -> str:
    """What the numbers depend on besides the code: torch's version, the CPU kernels, a matmul's bits."""
    gen = th.Generator().manual_seed(0)
    x = th.randn(257, 129, generator=gen)
    canary = hashlib.sha256(th.tanh(x @ x.T).numpy().tobytes()).hexdigest()[:16]
    return f"torch {th.__version__}, {th.backends.cpu.get_cpu_capability()}, canary {canary}"


def fixed_buffer_run() -> dict[str, np.ndarray]:
    """
    The tolerance twin's case: 1,000 random steps of Pendulum-v1 (no update), then a fast phase of 600 updates,
    200 online updates and a reference phase of 300, all eager, on that fixed buffer. With no env in the loop a
    rounding difference stays a rounding difference (one ulp on every parameter moves them by under 1e-6).
    """
    th.set_num_threads(1)
    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=1_000,
        batch_size=64,
        stabilization_freq=0,
        stabilization_compile=False,
        online_compile=False,
        policy_kwargs={"net_arch": [64, 64], "dropout_rate": 0.05},
        seed=0,
    )
    model.learn(1_000)
    model.stabilize(600)
    model.train(gradient_steps=200, batch_size=model.batch_size)
    model.stabilization_impl = "reference"
    model.stabilize(300)
    return parameters("fixed_buffer", model)


def parameters(case: str, model: SPEQ) -> dict[str, np.ndarray]:
    """The critics', targets' and actor's parameters and log(alpha), by name."""
    out: dict[str, np.ndarray] = {}
    for name, module in (("critic", model.critic), ("critic_target", model.critic_target), ("actor", model.actor)):
        for key, value in module.state_dict().items():
            out[f"{case}/{name}/{key}"] = value.detach().numpy().copy()
    out[f"{case}/log_ent_coef"] = model.log_ent_coef.detach().numpy().copy()
    return out


def run(case: str) -> dict[str, np.ndarray]:
    """Train the case and return its parameters, counters and phase statistics by name."""
    if case == "fixed_buffer":
        return fixed_buffer_run()
    th.set_num_threads(1)
    phases: list[dict[str, float]] = []

    class Record(StabilizationCallback):
        def on_phase_end(self, stats: PhaseStats) -> None:
            phases.append({k: v for k, v in stats.as_dict().items() if k not in TIMING_KEYS})

    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=500,
        batch_size=64,
        stabilization_freq=1_000,
        stabilization_steps=600,
        stabilization_compile=False,
        policy_kwargs={"net_arch": [64, 64], "dropout_rate": 0.05},
        seed=0,
        **CASES[case],
    )
    model.learn(2_000, callback=Record())
    out = parameters(case, model)
    counters = (
        "num_timesteps",
        "n_stabilization_phases",
        "critic_updates_online",
        "critic_updates_stabilization",
        "actor_updates",
        "total_gradient_steps",
    )
    for key in counters:
        out[f"{case}/counter/{key}"] = np.array(getattr(model, key))
    for i, stats in enumerate(phases):
        for key, value in stats.items():
            out[f"{case}/phase{i}/{key}"] = np.array(value if not math.isnan(value) else np.nan)
    return out


def record() -> None:
    arrays: dict[str, np.ndarray] = {"platform": np.array(platform())}
    for case in CASES:
        arrays.update(run(case))
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(REFERENCE, **arrays)
    print(f"wrote {REFERENCE} ({len(arrays)} arrays; {arrays['platform']})")


if __name__ == "__main__":
    record()
