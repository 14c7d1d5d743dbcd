"""
An independent yardstick: SPEQ written plainly from the paper and the authors' choices, in one file,
with no Stable-Baselines3 and nothing from this package.

    python benchmarks/plain_speq.py --env Hopper-v5 --seed 0 --steps 100000 --out benchmarks/results/hopper_100k

It writes ``<out>/runs/plain_speq__<env>__<seed>.csv`` in the reproduction harness's format (an
evaluation of 10 deterministic episodes every 5,000 env steps and right after each phase), so
``python benchmarks/reproduce.py report --out <out>`` draws it beside the package's runs. A gap
between the two separates "the algorithm at this scale" from "this package".

What it is (paper, Algorithm 1; authors' code): SAC at UTD 1 with two critics, each hidden layer
``Linear -> Dropout -> LayerNorm -> ReLU`` (dropout kept on in the targets), the actor loss with
the mean over the critics, alpha learned towards the MBPO target entropy, 5,000 random steps, and
after storing transition t, if (t + 1) % F == 0, N critic-only updates on uniform batches of the
whole buffer, then the online update of that step. Adam 3e-4 everywhere, batch 256, gamma 0.99,
tau 0.005, 2x256 networks.

It saves ``<out>/checkpoints/plain_speq__<env>__<seed>.pt`` at each 5,000-step evaluation and
writes the CSV so far to ``<out>/partial/``; run the same command again to continue an interrupted
run from there (the episode in progress is cut, as the harness does; the CSV's ``resumed_at`` names
where).
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

TARGET_ENTROPY = {"Hopper-v5": -1.0, "Walker2d-v5": -3.0, "Ant-v5": -4.0, "Humanoid-v5": -2.0}
DROPOUT = {"Hopper-v5": 1e-4, "Walker2d-v5": 5e-3, "Ant-v5": 1e-2, "Humanoid-v5": 1e-1}


class Critic(nn.Module):
    def __init__(self, in_dim: int, hidden: int, dropout: float):
        super().__init__()
        layers: list[nn.Module] = []
        for n_in in (in_dim, hidden):
            layers += [nn.Linear(n_in, hidden), nn.Dropout(dropout), nn.LayerNorm(hidden), nn.ReLU()]
        self.net = nn.Sequential(*layers, nn.Linear(hidden, 1))

    def forward(self, obs: th.Tensor, act: th.Tensor) -> th.Tensor:
        return self.net(th.cat([obs, act], dim=1))


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mean, self.log_std = nn.Linear(hidden, act_dim), nn.Linear(hidden, act_dim)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor]:
        h = self.net(obs)
        mean, log_std = self.mean(h), self.log_std(h).clamp(-20, 2)
        pre = mean if deterministic else mean + log_std.exp() * th.randn_like(mean)
        action = th.tanh(pre)
        normal = -0.5 * ((pre - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = (normal - th.log(1 - action.pow(2) + 1e-6)).sum(dim=1, keepdim=True)
        return action, log_prob


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--freq", type=int, default=10_000, help="F")
    parser.add_argument("--n-updates", type=int, default=75_000, help="N")
    parser.add_argument("--random-steps", type=int, default=5_000)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/hopper_100k")
    parser.add_argument("--no-checkpoint", dest="checkpoint", action="store_false")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env, eval_env = gym.make(args.env), gym.make(args.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]  # type: ignore[index]
    high = env.action_space.high  # type: ignore[attr-defined]
    hidden, batch, gamma, tau, lr = 256, 256, 0.99, 0.005, 3e-4
    actor = Actor(obs_dim, act_dim, hidden)
    critics = [Critic(obs_dim + act_dim, hidden, DROPOUT.get(args.env, 0.01)) for _ in range(2)]
    targets = [Critic(obs_dim + act_dim, hidden, DROPOUT.get(args.env, 0.01)) for _ in range(2)]
    for critic, target in zip(critics, targets):
        target.load_state_dict(critic.state_dict())  # targets stay in train mode: dropout on
    critic_params = [p for c in critics for p in c.parameters()]
    critic_opt = th.optim.Adam(critic_params, lr=lr)
    actor_opt = th.optim.Adam(actor.parameters(), lr=lr)
    log_alpha = th.zeros(1, requires_grad=True)
    alpha_opt = th.optim.Adam([log_alpha], lr=lr)
    target_entropy = TARGET_ENTROPY.get(args.env, -float(act_dim))

    size = args.steps
    dims = {"o": obs_dim, "a": act_dim, "r": 1, "o2": obs_dim, "d": 1}
    buf = {k: np.zeros((size, d), np.float32) for k, d in dims.items()}

    def sample() -> tuple[th.Tensor, ...]:
        idx = rng.integers(0, n_stored, size=batch)
        return tuple(th.as_tensor(x[idx]) for x in buf.values())

    def critic_update() -> th.Tensor:
        o, a, r, o2, d = sample()
        with th.no_grad():
            a2, logp2 = actor(o2)
            q_next = th.min(*(t(o2, a2) for t in targets))
            y = r + gamma * (1 - d) * (q_next - log_alpha.exp() * logp2)
        loss = sum(0.5 * (c(o, a) - y).pow(2).mean() for c in critics)
        critic_opt.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        critic_opt.step()
        with th.no_grad():
            for c, t in zip(critics, targets):
                for p, tp in zip(c.parameters(), t.parameters()):
                    tp.mul_(1 - tau).add_(tau * p)
        return o

    def actor_update(o: th.Tensor) -> None:  # on the critic update's batch, as SAC
        a, logp = actor(o)
        q = th.stack([c(o, a) for c in critics]).mean(dim=0)
        loss = (log_alpha.exp().detach() * logp - q).mean()
        actor_opt.zero_grad()
        loss.backward()
        actor_opt.step()
        alpha_loss = -(log_alpha * (logp.detach() + target_entropy)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()

    rows: list[dict] = []
    updates = {"critic": 0, "actor": 0}
    start = time.perf_counter()
    name = f"plain_speq__{args.env}__{args.seed}"
    path, checkpoint = Path(args.out) / "runs" / f"{name}.csv", Path(args.out) / "checkpoints" / f"{name}.pt"
    partial = Path(args.out) / "partial" / f"{name}.csv"
    nets: dict[str, nn.Module | th.optim.Optimizer] = {
        "actor": actor,
        "actor_opt": actor_opt,
        "critic_opt": critic_opt,
        "alpha_opt": alpha_opt,
    }
    nets |= {f"critic{i}": c for i, c in enumerate(critics)} | {f"target{i}": t for i, t in enumerate(targets)}
    first, resumed_at, phases = 1, "", 0
    if args.checkpoint and checkpoint.exists():
        state = th.load(checkpoint, weights_only=False)
        for key, module in nets.items():
            module.load_state_dict(state[key])
        with th.no_grad():
            log_alpha.copy_(state["log_alpha"])
        for key, array in state["buffer"].items():
            buf[key][: len(array)] = array
        rng.bit_generator.state = state["numpy_rng"]
        th.set_rng_state(state["torch_rng"])
        rows, updates, first, phases = state["rows"], state["updates"], state["t"] + 1, state["phases"]
        start -= state["elapsed"]
        resumed_at = f"{state['resumed_at']} {state['t']}".strip()
        print(f"resumed {name} at {state['t']} env steps", flush=True)

    def save(t: int, phases: int) -> None:
        # an unfinished run's CSV goes to <out>/partial/, which the harness's report does not read
        target = path if t >= args.steps else partial
        target.parent.mkdir(parents=True, exist_ok=True)
        with target.open("w", newline="") as f:
            writer = csv.DictWriter(f, list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        if args.checkpoint and t < args.steps:
            checkpoint.parent.mkdir(parents=True, exist_ok=True)
            buffer = {k: v[:t] for k, v in buf.items()}
            state = {key: module.state_dict() for key, module in nets.items()} | {
                "log_alpha": log_alpha.detach().clone(),
                "buffer": buffer,
                "numpy_rng": rng.bit_generator.state,
                "torch_rng": th.get_rng_state(),
                "rows": rows,
                "updates": updates,
                "t": t,
                "phases": phases,
                "elapsed": time.perf_counter() - start,
                "resumed_at": resumed_at,
            }
            th.save(state, checkpoint.with_suffix(".tmp"))
            checkpoint.with_suffix(".tmp").replace(checkpoint)

    def evaluate(t: int, phases: int) -> None:
        returns = []
        for episode in range(10):
            o, _ = eval_env.reset(seed=10_000 + episode)
            done, total = False, 0.0
            while not done:
                with th.no_grad():
                    a = actor(th.as_tensor(o, dtype=th.float32)[None], deterministic=True)[0][0].numpy()
                o, r, term, trunc, _ = eval_env.step(a * high)
                total, done = total + float(r), term or trunc
            returns.append(total)
        rows.append(
            {
                "system": "plain_speq",
                "env": args.env,
                "seed": args.seed,
                "scale": 1.0,
                "budget_of": "",
                "env_steps": t,
                "gradient_steps": 2 * updates["critic"] + updates["actor"],
                "wall_seconds": round(time.perf_counter() - start, 2),
                "mean_return": round(float(np.mean(returns)), 2),
                "std_return": round(float(np.std(returns)), 2),
                "phases": phases,
                "resumed_at": resumed_at,
            }
        )
        print(
            f"{name}: {t} env steps, {phases} phases, return {rows[-1]['mean_return']}, {rows[-1]['wall_seconds']:.0f} s",
            flush=True,
        )

    obs, _ = env.reset(seed=args.seed if first == 1 else int(rng.integers(2**31)))
    n_stored = first - 1  # transitions in the buffer
    for t in range(first, args.steps + 1):
        if t <= args.random_steps:
            action = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            with th.no_grad():
                action = actor(th.as_tensor(obs, dtype=th.float32)[None])[0][0].numpy()
        next_obs, reward, term, trunc, _ = env.step(action * high)
        i = t - 1
        buf["o"][i], buf["a"][i], buf["o2"][i] = obs, action, next_obs
        buf["r"][i], buf["d"][i] = reward, float(term)
        n_stored = t
        obs = next_obs
        if term or trunc:
            obs, _ = env.reset()
        if t % args.eval_every == 0:
            evaluate(t, phases)
        if t % args.freq == 0 and t >= args.random_steps:
            for _ in range(args.n_updates):  # the stabilization phase: critics only
                critic_update()
                updates["critic"] += 1
            phases += 1
            evaluate(t, phases)
        if t > args.random_steps:
            actor_update(critic_update())
            updates["critic"] += 1
            updates["actor"] += 1
        if t % args.eval_every == 0 and t < args.steps:
            save(t, phases)  # after this step's updates: a resumed run starts at step t + 1
    evaluate(args.steps, phases)
    save(args.steps, phases)
    checkpoint.unlink(missing_ok=True)
    partial.unlink(missing_ok=True)
    print(f"wrote {path}: return {rows[-1]['mean_return']} after {args.steps} steps in {rows[-1]['wall_seconds']} s")


if __name__ == "__main__":
    main()
