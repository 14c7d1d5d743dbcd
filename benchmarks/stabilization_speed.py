"""
How fast is a stabilization phase? ``model.stabilize(n)`` against a plain reference update, side by side.

    python benchmarks/stabilization_speed.py                 # Hopper- and Humanoid-sized, CPU
    python benchmarks/stabilization_speed.py --device cuda --updates 2000
    python benchmarks/stabilization_speed.py --full-phase    # also time one 75,000-update Humanoid phase

(a) ``reference``: the update written plainly from the paper and the authors' code, the yardstick:
    two separate critic modules (``Linear -> Dropout -> LayerNorm -> ReLU``), SB3-style numpy buffer
    sampling, an actor forward pass every update, dropout on in the target, ``torch.optim.Adam``
    defaults and a per-parameter Polyak loop.
(b) ``sb3_speq``: ``SPEQ.stabilize(n)`` on a model holding the same buffer, twice: ``eager`` (the
    autograd update, ``stabilization_compile=False``) and ``compiled`` (``stabilization_compile=True``,
    what the default ``"auto"`` uses on CPU for phases of 10,000 updates or more, e.g. the paper's
    75,000). The one-off compilation time is reported on its own.

Both run in the same process with the same thread settings, alternating, ``--repeats`` times; the
table shows medians. The arithmetic limit is the update's matmul FLOPs divided by the measured
throughput of a batch x hidden x hidden matmul on this machine.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_speq import SPEQ

PROBLEMS = {"hopper": (11, 3), "humanoid": (348, 17)}


class ReferenceCritic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden),
            nn.Dropout(dropout),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.Dropout(dropout),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )

    def forward(self, obs: th.Tensor, act: th.Tensor) -> th.Tensor:
        return self.net(th.cat([obs, act], dim=1))


class ReferenceActor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.latent = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mu, self.log_std = nn.Linear(hidden, act_dim), nn.Linear(hidden, act_dim)

    def sample(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        latent = self.latent(obs)
        mean, log_std = self.mu(latent), self.log_std(latent).clamp(-20, 2)
        std = log_std.exp()
        u = mean + std * th.randn_like(mean)
        action = th.tanh(u)
        log_prob = th.distributions.Normal(mean, std).log_prob(u).sum(1) - th.log(1 - action.pow(2) + 1e-6).sum(1)
        return action, log_prob.unsqueeze(1)


class ReferencePhase:
    """(a): the plain update, written as in the authors' ``finetune_offline``."""

    def __init__(self, buffer: dict[str, np.ndarray], obs_dim: int, act_dim: int, args: argparse.Namespace):
        self.device, self.batch, self.buffer = th.device(args.device), args.batch_size, buffer
        self.q = [ReferenceCritic(obs_dim, act_dim, args.hidden, args.dropout).to(self.device) for _ in range(2)]
        self.q_target = [ReferenceCritic(obs_dim, act_dim, args.hidden, args.dropout).to(self.device) for _ in range(2)]
        for q, target in zip(self.q, self.q_target):
            target.load_state_dict(q.state_dict())
        self.actor = ReferenceActor(obs_dim, act_dim, args.hidden).to(self.device)
        self.optimizer = th.optim.Adam([p for q in self.q for p in q.parameters()], lr=3e-4)
        self.alpha, self.gamma, self.tau = 0.2, 0.99, 0.005

    def update(self) -> float:
        idx = np.random.randint(0, len(self.buffer["rewards"]), size=self.batch)
        obs, act, rew, next_obs, done = (
            th.as_tensor(self.buffer[k][idx], device=self.device) for k in ("obs", "actions", "rewards", "next_obs", "dones")
        )
        with th.no_grad():
            next_act, next_log_prob = self.actor.sample(next_obs)
            next_q = th.min(*(target(next_obs, next_act) for target in self.q_target))
            y = rew + self.gamma * (1 - done) * (next_q - self.alpha * next_log_prob)
        loss = sum(0.5 * F.mse_loss(q(obs, act), y) for q in self.q)
        self.optimizer.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        self.optimizer.step()
        with th.no_grad():
            for q, target in zip(self.q, self.q_target):
                for p, p_target in zip(q.parameters(), target.parameters()):
                    p_target.mul_(1 - self.tau).add_(self.tau * p)
        return loss.item()  # type: ignore[union-attr]


def make_buffer(obs_dim: int, act_dim: int, size: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((size, obs_dim), dtype=np.float32),
        "actions": rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal((size, 1), dtype=np.float32),
        "next_obs": rng.standard_normal((size, obs_dim), dtype=np.float32),
        "dones": (rng.uniform(size=(size, 1)) < 0.01).astype(np.float32),
    }


def make_model(buffer: dict[str, np.ndarray], obs_dim: int, act_dim: int, args: argparse.Namespace) -> SPEQ:
    """A SPEQ model whose replay buffer holds ``buffer`` (no env needed: spaces are enough)."""
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    class Dummy(gym.Env):
        observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = spaces.Box(-1, 1, (act_dim,), np.float32)

        def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):  # type: ignore[no-untyped-def]
            return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

    size = len(buffer["rewards"])
    model = SPEQ(
        "MlpPolicy",
        make_vec_env(Dummy, n_envs=1),
        buffer_size=size,
        batch_size=args.batch_size,
        stabilization_freq=0,
        policy_kwargs={"net_arch": [args.hidden, args.hidden], "dropout_rate": args.dropout},
        device=args.device,
        seed=0,
    )
    model.set_logger(configure(None, []))
    rb = model.replay_buffer
    assert rb is not None
    rb.observations[:, 0] = buffer["obs"]
    rb.next_observations[:, 0] = buffer["next_obs"]
    rb.actions[:, 0] = buffer["actions"]
    rb.rewards[:, 0] = buffer["rewards"][:, 0]
    rb.dones[:, 0] = buffer["dones"][:, 0]
    rb.full = True
    return model


def update_flops(obs_dim: int, act_dim: int, hidden: int, batch: int, n_critics: int = 2) -> float:
    """Matmul FLOPs of one critic update: target forward, online forward, backward (weights; inputs
    except the first layer's), for every critic. Elementwise work is not counted."""
    dims = [obs_dim + act_dim, hidden, hidden, 1]
    forward = sum(2 * batch * a * b for a, b in itertools.pairwise(dims))
    backward_weights = forward
    backward_inputs = forward - 2 * batch * dims[0] * dims[1]
    return n_critics * (forward + forward + backward_weights + backward_inputs)


def matmul_throughput(batch: int, hidden: int, device: th.device, seconds: float = 1.0) -> float:
    a, b = th.randn(batch, hidden, device=device), th.randn(hidden, hidden, device=device)
    for _ in range(10):
        a @ b
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(50):
            a @ b
        n += 50
        if device.type == "cuda":
            th.cuda.synchronize()
    return n * 2 * batch * hidden * hidden / (time.perf_counter() - start)


def timed(fn, n: int, device: th.device) -> float:  # type: ignore[no-untyped-def]
    if device.type == "cuda":
        th.cuda.synchronize()
    start = time.perf_counter()
    fn(n)
    if device.type == "cuda":
        th.cuda.synchronize()
    return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--dropout", type=float, default=0.01)
    parser.add_argument("--updates", type=int, default=500, help="updates per timed block")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--full-phase", action="store_true", help="also time one 75,000-update phase (Humanoid)")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled update")
    parser.add_argument("--json", default="benchmarks/results/stabilization_speed.json")
    args = parser.parse_args()
    if args.threads > 0:
        th.set_num_threads(args.threads)
    device = th.device(args.device)
    throughput = matmul_throughput(args.batch_size, args.hidden, device)
    results = []
    for name in args.problems:
        obs_dim, act_dim = PROBLEMS[name]
        buffer = make_buffer(obs_dim, act_dim, args.buffer_size, seed=0)
        reference = ReferencePhase(buffer, obs_dim, act_dim, args)
        model = make_model(buffer, obs_dim, act_dim, args)
        model.stabilization_compile = False
        runs = {"reference": lambda n, ref=reference: [ref.update() for _ in range(n)], "eager": model.stabilize}
        # ``stabilize(n)`` freezes the buffer and measures the Q-bias once per phase (amortised over
        # N = 75,000 updates in real runs); the per-update figure is the steady state, that set-up
        # (the time of a one-update phase) is reported on its own
        freeze = statistics.median(timed(lambda n, m=model: m.stabilize(1), 1, device) for _ in range(3))
        compile_s = float("nan")
        if not args.no_compile:
            compiled = make_model(buffer, obs_dim, act_dim, args)
            compiled.stabilization_compile = True
            start = time.perf_counter()
            compiled.stabilize(1)  # the first call compiles (once per process and shape)
            compile_s = time.perf_counter() - start - freeze
            runs["compiled"] = compiled.stabilize
        for fn in runs.values():
            fn(20)  # warm-up
        times: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(args.repeats):
            for key, fn in runs.items():
                times[key].append(timed(fn, args.updates, device) - (freeze / args.updates if key != "reference" else 0.0))
        flops = update_flops(obs_dim, act_dim, args.hidden, args.batch_size)
        limit = flops / throughput
        ref = statistics.median(times["reference"])
        row: dict[str, object] = {
            "problem": name,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "reference_ms": ref * 1e3,
            "reference_updates_per_s": 1 / ref,
            "phase_setup_s": freeze,
            "compile_s": compile_s,
            "update_gflop": flops / 1e9,
            "limit_ms": limit * 1e3,
        }
        for key in runs:
            t = statistics.median(times[key])
            row[f"{key}_ms"] = t * 1e3
            row[f"all_{key}_ms"] = [x * 1e3 for x in times[key]]
            if key != "reference":
                row[f"{key}_updates_per_s"] = 1 / t
                row[f"{key}_speedup"] = ref / t
                # per repeat, the ratio of the two measured side by side
                row[f"{key}_speedup_paired_median"] = statistics.median(r / x for r, x in zip(times["reference"], times[key]))
                row[f"{key}_fraction_of_limit"] = limit / t
        if args.full_phase and name == "humanoid":
            best = runs.get("compiled", model.stabilize)
            row["full_phase_75000_s"] = timed(best, 75_000, device) * 75_000
        results.append(row)

    cpu = platform.processor() or platform.machine()
    print(f"device={device} threads={th.get_num_threads()} torch={th.__version__} cpu={cpu}")
    print(f"buffer={args.buffer_size} batch={args.batch_size} hidden={args.hidden} dropout={args.dropout}")
    print(f"matmul throughput ({args.batch_size}x{args.hidden}x{args.hidden}): {throughput / 1e9:.1f} GFLOP/s")
    kinds = [k for k in ("eager", "compiled") if f"{k}_ms" in results[0]]
    print("| problem | reference ms | " + " | ".join(f"{k} ms | {k} speed-up | {k} of limit" for k in kinds) + " | limit ms |")
    print("|---|---|" + "---|---|---|" * len(kinds) + "---|")
    for r in results:
        cells = [f"{r['problem']} ({r['obs_dim']}/{r['act_dim']})", f"{r['reference_ms']:.2f}"]
        for k in kinds:
            cells += [f"{r[f'{k}_ms']:.2f}", f"{r[f'{k}_speedup']:.2f}x", f"{100 * r[f'{k}_fraction_of_limit']:.0f}%"]  # type: ignore[operator]
        print("| " + " | ".join(cells) + f" | {r['limit_ms']:.2f} |")
    for r in results:
        setup = f"phase set-up (buffer freeze + actor pass over {args.buffer_size:,} states, Q-bias)"
        print(f"  {r['problem']}: {setup} {r['phase_setup_s']:.2f} s, compilation {r['compile_s']:.1f} s (once)")
        if "full_phase_75000_s" in r:
            print(f"  full 75,000-update {r['problem']} phase: {r['full_phase_75000_s']:.1f} s")
    out = {"device": str(device), "threads": th.get_num_threads(), "torch": th.__version__, "args": vars(args)}
    out.update({"matmul_gflops": throughput / 1e9, "results": results})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
