"""
What a held-out validation signal does over one full stabilization phase.

    python benchmarks/validation_curve.py --model run/model.zip --buffer run/replay_buffer.pkl

Loads a SPEQ model and its replay buffer (a checkpoint of ``benchmarks/reproduce.py run``, say),
runs one phase of ``--updates`` updates that never stops early (patience above N, nothing restored)
and prints, every ``--check-freq`` updates, both early-stopping metrics on the same held-out set
(the TD error, ``"td"``, and the policy loss, ``"policy"``; dropout off, actions fixed for the phase)
next to the critics' bias against the discounted Monte-Carlo return of the buffer's last episodes
(:func:`sb3_speq.common.diagnostics.q_bias`). It answers whether the metric that stops a phase
moves with what the phase is for.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch as th

from sb3_speq import SPEQ
from sb3_speq.common.diagnostics import q_bias
from sb3_speq.speq import early_stopping
from sb3_speq.speq.early_stopping import EarlyStopping


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True)
    parser.add_argument("--buffer", required=True)
    parser.add_argument("--updates", type=int, default=75_000)
    parser.add_argument("--check-freq", type=int, default=2_500)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the curve here")
    parser.add_argument("--plot", default=None, help="also draw the curve here (.png)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    model = SPEQ.load(args.model, device="cpu")
    model.load_replay_buffer(args.buffer)
    model.set_random_seed(args.seed)
    # the metric is recorded, never acted on
    model.early_stopping = EarlyStopping(patience=args.updates + 1, check_freq=args.check_freq, restore_best=False)
    rows: list[dict[str, float]] = []
    check = early_stopping.PhaseValidation.check

    def recording_check(self: early_stopping.PhaseValidation, step: int) -> bool:
        stop = check(self, step)
        settings = self.settings
        self.settings = dataclasses.replace(settings, metric="policy")
        policy = self.metric()
        self.settings = settings
        bias = q_bias(self.model)
        rows.append(
            {
                "update": step,
                "td": self.curve[-1][1],
                "policy": policy,
                "q_bias": bias["bias"],
                "normalized_q_bias": bias["normalized_bias"],
            }
        )
        print(" | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in rows[-1].values()), flush=True)
        return stop

    early_stopping.PhaseValidation.check = recording_check  # type: ignore[method-assign]
    print(f"buffer {model.replay_buffer.size():,} transitions, timestep {model.num_timesteps:,}")  # type: ignore[union-attr]
    print("update | td | policy | q_bias | normalized_q_bias")
    stats = model.stabilize(args.updates).as_dict()
    print({k: round(v, 4) for k, v in stats.items()})
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "curve": rows, "stats": stats}, indent=2))
    if args.plot:
        plot(rows, args.plot, f"one phase at {model.num_timesteps:,} env steps ({model.replay_buffer.size():,} transitions)")  # type: ignore[union-attr]


def plot(rows: list[dict[str, float]], path: str, title: str) -> None:
    """Each series against the phase's updates, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    updates = [row["update"] for row in rows]
    series = [
        ("td", 'held-out TD error ("td")'),
        ("policy", 'held-out policy loss ("policy")'),
        ("q_bias", "Q-bias against the MC return"),
    ]
    fig, axes = plt.subplots(1, len(series), figsize=(11, 3.2))
    for ax, (key, label) in zip(axes, series):
        ax.plot(updates, [row[key] for row in rows], marker="o", markersize=3)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("updates in the phase")
        ax.grid(alpha=0.3)
    axes[-1].axhline(0.0, color="grey", linewidth=0.8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
