"""The command line of ``benchmarks/reproduce.py``: ``run``, ``report`` and ``status``."""

from __future__ import annotations

import argparse
import ast
import json
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from harness.cluster import run_on_ray
from harness.records import HARNESS_KEYS, run_name, run_settings, settings_changed, status
from harness.report import report
from harness.run import checkpoint_on_signal, run_one


def parse_overrides(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """
    ``["key=value", ...]`` to constructor (``--set``) or ``gym.make`` (``--env-set``) arguments: a value is a
    Python literal, a ``dict(k=literal, ...)`` or a bare word (a string); the keys the harness sets itself are
    refused.
    """
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise SystemExit(f"{flag}: expected KEY=VALUE with KEY a parameter name, got {pair!r}")
        if key in HARNESS_KEYS and flag == "--set":
            raise SystemExit(f"--set {key}: the harness sets {key} itself ({HARNESS_KEYS[key]})")
        try:
            overrides[key] = literal(value)
        except (ValueError, SyntaxError):
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", value):
                raise SystemExit(
                    f"{flag} {key}: {value!r} is not a Python literal, a dict(...) of literals or a word"
                ) from None
            overrides[key] = value
    return overrides


def literal(text: str) -> Any:
    """A Python literal, or ``dict(key=literal, ...)`` as the policy_kwargs of RL Zoo's YAML write it."""
    node = ast.parse(text, mode="eval").body
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords if kw.arg is not None}
    return ast.literal_eval(node)


def check_jobs(jobs: list[tuple[str, str, int]], args: dict) -> None:
    """
    Refuse, before any run starts, what would fail or mislead later: a preset that rejects an
    override, and a finished or checkpointed run whose recorded settings differ from these.
    """
    import gymnasium as gym

    from sb3_speq.presets import make_model

    for env_id in sorted({e for _, e, _ in jobs}):
        try:
            gym.spec(env_id)
        except gym.error.Error as error:
            raise SystemExit(f"--envs {env_id}: {error}") from None
    for system, env_id in sorted({(s, e) for s, e, _ in jobs}):
        try:  # every check the constructor runs: the model built as the run will build it (its buffer left unwritten)
            make_model(system, env_id, scale=args["scale"], seed=0, device="cpu", **args["overrides"])
        except (TypeError, ValueError) as error:
            raise SystemExit(f"--systems {system} --envs {env_id}: {error}") from None
    for env_id in sorted({e for _, e, _ in jobs}) if args.get("env_kwargs") else []:
        try:
            gym.make(env_id, **args["env_kwargs"]).close()
        except (TypeError, ValueError, gym.error.Error) as error:
            raise SystemExit(f"--env-set for {env_id}: {error}") from None
    for system, env_id, seed in jobs:
        name, wanted = run_name(system, env_id, seed, args), run_settings(system, args)
        out = Path(args["out"])
        for where in (out / "runs" / f"{name}.json", out / "checkpoints" / name / "state.json"):
            if where.exists():
                recorded = json.loads(where.read_text())
                recorded = recorded.get("settings", wanted) if where.name == "state.json" else recorded
                changed = settings_changed(recorded, wanted)
                if changed:
                    raise SystemExit(
                        f"{name}: {where} was made with other settings (recorded, now): {changed}. "
                        "Give the variant another --tag, or another --out, or delete the old run"
                    )


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The command line: ``run``, ``report`` and ``status`` (``description``: the help's text, reproduce.py's docstring)."""
    parser = argparse.ArgumentParser(description=description or __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate (skips finished runs)")
    run.add_argument("--envs", nargs="+", default=["Hopper-v5"])
    run.add_argument("--systems", nargs="+", default=["sac", "droq", "speq"])
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument("--steps", type=int, default=300_000, help="env steps per run")
    run.add_argument("--scale", type=float, default=1.0, help="shrinks random steps, F, N and the eval interval")
    run.add_argument("--budget-of", default=None, help="stop every run at this system's gradient budget (Figure 3)")
    run.add_argument("--eval-episodes", type=int, default=10)
    run.add_argument("--eval-every", type=int, default=None, help="env steps between evaluations (default 1,000 x scale)")
    run.add_argument("--workers", type=int, default=1)
    run.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    run.add_argument("--device", default="cpu")
    run.add_argument(
        "--no-checkpoint",
        dest="checkpoint",
        action="store_false",
        help="do not save <out>/checkpoints/<run>/ at each evaluation (by default an interrupted run continues from it)",
    )
    run.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="constructor arguments that win over every preset's (Python literals, e.g. "
        "'early_stopping=dict(min_steps=35000)', merged into the preset's dict); needs --tag; a run resumes or "
        "is skipped only with the settings it was made with",
    )
    run.add_argument(
        "--env-set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        dest="env_kwargs",
        help="gym.make arguments for training and evaluation (e.g. include_cfrc_ext_in_observation=False); needs --tag",
    )
    run.add_argument("--tag", default="", help="names the --set / --env-set variant: its runs are <system>+<tag>")
    run.add_argument(
        "--save-model",
        default=None,
        metavar="DIR",
        help="save each run's final model as DIR/<run>.zip (SB3's save: load it with SPEQ.load or SAC.load)",
    )
    run.add_argument("--out", default="benchmarks/results/reproduce")
    run.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run each (system, env, seed) as a Ray task on the cluster at ADDRESS ('auto', a head's host:port or "
        "ray://host:port), --threads CPUs each; the results are written into --out here",
    )
    run.add_argument("--ray-retries", type=int, default=3, help="with --ray: times a failed task is tried again")
    rep = sub.add_parser("report", help="Table 1, figures and aggregate metrics from finished runs")
    rep.add_argument("--out", default="benchmarks/results/reproduce")
    rep.add_argument(
        "--anchors",
        type=Path,
        default=None,
        help="published curves of other code (benchmarks/anchors/simbav2_archive_v4_300k.csv): reference bands in the "
        "per-env figures and a reference table",
    )
    rep.add_argument(
        "--minutes",
        type=Path,
        default=None,
        help="minutes.json of benchmarks/end_to_end.py: minutes measured alike for every system (default: the runs' "
        "own wall clocks)",
    )
    stat = sub.add_parser("status", help="how far every run under --out has got: done, or in progress (checkpointed)")
    stat.add_argument("--out", default="benchmarks/results/reproduce")
    stat.add_argument(
        "--export",
        type=Path,
        default=None,
        metavar="DIR",
        help="write each run in progress's evaluations so far as DIR/<run>.csv (not into --out/runs: a run there is done)",
    )
    return parser


def main(description: str | None = None) -> None:
    """``benchmarks/reproduce.py``'s command line (``description``: its help text)."""
    parser = build_parser(description)
    args = parser.parse_args()
    out = Path(args.out)
    if args.command == "status":
        if not out.is_dir():
            parser.error(f"--out: no folder {out}")
        print("\n".join(status(out, args.export)))
        return
    if args.command == "report":
        if args.minutes is not None and not args.minutes.is_file():
            parser.error(f"--minutes: no file {args.minutes} (benchmarks/end_to_end.py writes minutes.json)")
        if args.anchors is not None and not args.anchors.is_file():
            parser.error(f"--anchors: no file {args.anchors}")
        report(out, args.minutes, args.anchors)
        return
    counts = {
        "--steps": args.steps,
        "--eval-episodes": args.eval_episodes,
        "--workers": args.workers,
        "--threads": args.threads,
        "--eval-every": 1 if args.eval_every is None else args.eval_every,
    }
    for flag, value in counts.items():
        if value < 1:
            parser.error(f"{flag} must be at least 1, got {value}")
    if args.ray_retries < 0:
        parser.error(f"--ray-retries must be at least 0, got {args.ray_retries}")
    if any(seed < 0 for seed in args.seeds):
        parser.error(f"--seeds must be integers >= 0, got {args.seeds}")
    from sb3_speq.presets import PRESETS

    unknown = [s for s in args.systems if s not in PRESETS]
    if unknown:
        raise SystemExit(f"--systems: unknown {unknown}; choose from {sorted(PRESETS)}")
    if args.save_model is not None and Path(args.save_model).exists() and not Path(args.save_model).is_dir():
        parser.error(f"--save-model: {args.save_model} is a file, not a folder")
    if args.budget_of is not None and args.budget_of not in PRESETS:
        parser.error(f"--budget-of: unknown system {args.budget_of!r}; choose from {sorted(PRESETS)}")
    overrides, env_kwargs = parse_overrides(args.overrides), parse_overrides(args.env_kwargs, "--env-set")
    if (overrides or env_kwargs or args.tag) and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        flag = "--set" if overrides else "--env-set"
        need = f"{flag} needs a --tag" if (overrides or env_kwargs) and not args.tag else "--tag"
        raise SystemExit(f"{need}: letters, digits, '_', '.' or '-' to name the variant, got {args.tag!r}")
    settings = vars(args) | {"out": str(out), "overrides": overrides, "env_kwargs": env_kwargs}
    jobs = [(s, e, seed) for seed in args.seeds for e in args.envs for s in args.systems]
    check_jobs(jobs, settings)
    if args.checkpoint:
        checkpoint_on_signal()  # a SIGUSR1 meant for the workers does not end their parent
    if args.ray is not None:
        failed = run_on_ray(jobs, settings)
        if failed:
            raise SystemExit(f"{failed} run(s) failed on every attempt")
    elif args.workers <= 1:
        for job in jobs:
            print(run_one(*job, settings), flush=True)
    else:
        with ProcessPoolExecutor(args.workers) as pool:
            for message in pool.map(run_one, *zip(*jobs), [settings] * len(jobs)):
                print(message, flush=True)
