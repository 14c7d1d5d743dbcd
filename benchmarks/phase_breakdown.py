"""
Where one fast-phase update's time goes: the pieces of ``FastStabilization.update`` timed one by one.

    python benchmarks/phase_breakdown.py                       # Hopper-sized, 2 threads
    python benchmarks/phase_breakdown.py --problem humanoid --threads 1 --eager

The model and its 100,000-transition buffer are the ones of ``benchmarks/stabilization_speed.py``.
Timing each piece adds a few ``perf_counter`` calls per update; on GPU the pieces are not
synchronised, so use it on CPU.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import torch as th

from sb3_speq.speq.losses import FastStabilization, target_subset

PIECES = (
    "batch indices",
    "rows and noise",
    "dropout masks",
    "forward (compiled)",
    "loss read",
    "zero_grad",
    "backward (compiled)",
    "Adam.step()",
    "target update",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problem", default="hopper", choices=["hopper", "humanoid"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=1_000)
    parser.add_argument("--dropout", type=float, default=0.01)
    parser.add_argument("--eager", action="store_true", help="time the eager update instead of the compiled one")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    path = Path(__file__).with_name("stabilization_speed.py")
    spec = importlib.util.spec_from_file_location("stabilization_speed", path)
    assert spec is not None and spec.loader is not None
    speed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(speed)
    obs_dim, act_dim = speed.PROBLEMS[args.problem]
    settings = argparse.Namespace(batch_size=256, hidden=256, dropout=args.dropout, device="cpu")
    model = speed.make_model(speed.make_buffer(obs_dim, act_dim, 100_000, seed=0), obs_dim, act_dim, settings)
    model.policy.set_training_mode(True)
    model.critic_target.set_training_mode(model.policy.target_dropout)
    fast = FastStabilization(model, model.phase_settings(args.updates), compile=not args.eager)
    loss_of = fast.loss  # the pieces of RowCriticLoss.__call__, one by one
    seconds = dict.fromkeys(PIECES, 0.0)
    clock = time.perf_counter

    def run(n: int, record: bool) -> None:
        for _ in range(n):
            t = [clock()]
            indices = fast.sample_indices()
            t.append(clock())
            rows = fast.table.index_select(0, indices)
            noise = th.randn(fast.batch_size, fast.widths[1])
            subset = target_subset(loss_of.critic.n_critics, loss_of.n_target, fast.device)
            t.append(clock())
            masks = loss_of.critic.dropout_masks(fast.batch_size, sampler=loss_of.sampler)
            target_masks = loss_of.critic_target.dropout_masks(fast.batch_size, sampler=loss_of.target_sampler)
            t.append(clock())
            loss = loss_of.loss_fn(
                loss_of.params,
                loss_of.target_params,
                rows,
                noise,
                masks,
                target_masks,
                fast.ent_coef,
                subset,
                fast.widths,
                loss_of.n_layers,
            )
            t.append(clock())
            loss.item()
            t.append(clock())
            fast.optimizer.zero_grad(set_to_none=True)
            t.append(clock())
            loss.backward()
            t.append(clock())
            fast.optimizer.step()
            t.append(clock())
            with th.no_grad():  # critic_step's target update
                for target, param in zip(loss_of.target_params, loss_of.params):
                    target.lerp_(param, fast.tau)
            t.append(clock())
            if record:
                for piece, start, stop in zip(PIECES, t, t[1:]):
                    seconds[piece] += stop - start

    run(100, record=False)  # compiles and warms up
    run(args.updates, record=True)
    fast.optimizer.zero_grad(set_to_none=True)  # nothing left attached to the critics
    total = sum(seconds.values())
    kind = "eager" if args.eager else "compiled"
    print(
        f"{args.problem}-sized ({obs_dim}/{act_dim}), {kind}, {args.threads} threads, dropout {args.dropout}: "
        f"{total / args.updates * 1e3:.2f} ms per update"
    )
    print("| piece | us per update | share |")
    print("|---|---|---|")
    for piece, value in seconds.items():
        print(f"| {piece} | {value / args.updates * 1e6:.0f} | {value / total:.0%} |")


if __name__ == "__main__":
    main()
