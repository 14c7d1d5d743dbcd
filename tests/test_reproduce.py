"""The reproduction harness (benchmarks/reproduce.py) end to end at a tiny scale."""

from __future__ import annotations

import csv
import importlib
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sb3_speq.presets import dry_count

ROOT = Path(__file__).resolve().parents[1]
COMMON = ["--envs", "Pendulum-v1", "--seeds", "0", "--steps", "200", "--scale", "0.02", "--eval-episodes", "1"]


def harness(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), *args]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def harness_module(name: str) -> Any:
    """A module of ``benchmarks/harness`` (the package behind reproduce.py), imported as the script imports it."""
    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.insert(0, str(ROOT / "benchmarks"))
    return importlib.import_module(f"harness.{name}")


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_run_resume_budget_and_report(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path), "--workers", "1", "--threads", "1"]
    harness("run", "--systems", "sac", "speq", *COMMON, *out)
    speq = rows(tmp_path / "runs" / "speq__Pendulum-v1__0.csv")
    # one row per evaluation (every 1,000 x 0.02 = 20 env steps), gradient steps as counted
    assert [int(r["env_steps"]) for r in speq][-1] == 200
    assert int(speq[-1]["gradient_steps"]) == dry_count("speq", 200, learning_starts=100, scale=0.02).total
    assert {"system", "env", "seed", "env_steps", "gradient_steps", "wall_seconds", "mean_return"} <= set(speq[0])

    # finished runs are skipped
    again = harness("run", "--systems", "sac", "speq", *COMMON, *out)
    assert again.stdout.count("(done)") == 2 and "return" not in again.stdout

    # Figure 3: SAC stopped at SPEQ's gradient budget, which it reaches only with more env steps
    harness("run", "--systems", "sac", "--budget-of", "speq", *COMMON, *out)
    budget = rows(tmp_path / "runs" / "sac__Pendulum-v1__0__budget-speq.csv")
    speq_budget = int(speq[-1]["gradient_steps"])
    assert speq_budget <= int(budget[-1]["gradient_steps"]) <= speq_budget + 3
    assert int(budget[-1]["env_steps"]) > 200

    report = harness("report", "--out", str(tmp_path))
    table = (tmp_path / "table1.md").read_text()
    assert "the final model's (1 episode)" in table  # --eval-episodes 1, as the runs recorded it
    assert f"| speq | {speq_budget:,} |" in table
    assert "At the gradient budget of speq (Figure 3)" in table
    # SAC and SPEQ alone: their difference, under a heading that names no DroQ
    assert "What the phases and the critics add (difference" in table and "| Pendulum-v1 | both: speq - sac |" in table
    # SPEQ's own run ends on its budget, so it is in the Figure 3 table beside the stopped SAC run
    budget_table = table.split("At the gradient budget of speq")[1].split("Stabilization phases")[0]
    assert re.search(rf"\| speq \| [-\d.,]+ \(1\) \| 200 \| {speq_budget:,} \|", budget_table), budget_table
    sac_steps = int(budget[-1]["env_steps"])
    assert re.search(rf"\| sac \| [-\d.,]+ \(1\) \| {sac_steps:,} \|", budget_table), budget_table
    # the phases table: one run, one phase (at F = 200 env steps) of N = 75,000 x 0.02 updates
    assert "| speq | Pendulum-v1 | 1 | 1.0 | 1,500 | 1,500 | 0 of 1 |" in table, table
    for figure in ("figure1_score_vs_gradient_steps.png", "score_vs_env_steps.png", "figure3_equal_budget.png"):
        assert (tmp_path / "figures" / figure).stat().st_size > 10_000, report.stdout


def test_a_variant_of_a_preset(tmp_path: Path) -> None:
    # --set overrides the preset's arguments; --tag names the variant in files, CSVs and the report
    out = ["--out", str(tmp_path), "--threads", "1"]
    # every change is under a tolerance of 1: the rule stops at the end of its warm-up (N = 75,000 x 0.02 = 1,500)
    variant = ["--set", "early_stopping=dict(min_steps=1000, tolerance=1.0)", "--tag", "warmup"]
    harness("run", "--systems", "speq_converged", *variant, *COMMON, *out)
    run = rows(tmp_path / "runs" / "speq_converged+warmup__Pendulum-v1__0.csv")
    assert {r["system"] for r in run} == {"speq_converged+warmup"}
    (phase,) = rows(tmp_path / "phases" / "speq_converged+warmup__Pendulum-v1__0.csv")
    assert float(phase["updates"]) == 1_000
    assert "| speq_converged+warmup | Pendulum-v1 | 1 | 1.0 |" in (harness("report", *out[:2]).stdout)
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", "--set", "n=1", *COMMON, *out]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode != 0 and "--set needs a --tag" in result.stderr


def test_a_variant_of_an_environment(tmp_path: Path) -> None:
    # --env-set reaches gym.make for evaluation (and training): 50-step Pendulum episodes can lose
    # at most 50 x 16.3 = 815, where an untrained policy's 200-step episodes lose about 1,200
    out = ["--out", str(tmp_path), "--threads", "1"]
    models = tmp_path / "models"
    harness(
        "run",
        "--systems",
        "sac",
        "--env-set",
        "max_episode_steps=50",
        "--tag",
        "short",
        *COMMON,
        *out,
        "--save-model",
        str(models),
    )
    run = rows(tmp_path / "runs" / "sac+short__Pendulum-v1__0.csv")
    from stable_baselines3 import SAC

    assert SAC.load(models / "sac+short__Pendulum-v1__0.zip").num_timesteps == 200  # --save-model: the final model
    assert all(-816 < float(r["mean_return"]) < 0 for r in run), [r["mean_return"] for r in run]
    recorded = json.loads((tmp_path / "runs" / "sac+short__Pendulum-v1__0.json").read_text())
    assert recorded["env_kwargs"] == "[('max_episode_steps', 50)]"
    assert "--env-set needs a --tag" in refused("run", "--env-set", "max_episode_steps=50", *COMMON, *out)
    error = refused("run", "--env-set", "no_such_argument=1", "--tag", "t", *COMMON, *out)
    assert "--env-set for Pendulum-v1" in error and "no_such_argument" in error


def test_crossq_runs_through_the_harness_with_its_own_class(tmp_path: Path) -> None:
    """sb3-contrib's CrossQ in run (with --set and --env-set), status and report; its gradient steps as counted."""
    out = ["--out", str(tmp_path), "--threads", "1"]
    variant = ["--set", "policy_kwargs=dict(net_arch=[16])", "--env-set", "max_episode_steps=100", "--tag", "tiny"]
    harness("run", "--systems", "crossq_small", "crossq", *variant, *COMMON, *out)
    for system in ("crossq_small", "crossq"):
        run = rows(tmp_path / "runs" / f"{system}+tiny__Pendulum-v1__0.csv")
        assert int(run[-1]["env_steps"]) == 200
        assert int(run[-1]["gradient_steps"]) == dry_count(system, 200, learning_starts=100).total == 2 * 100 + 33
        assert all(-1_700 < float(r["mean_return"]) < 0 for r in run)  # 100-step episodes
        made_by = json.loads((tmp_path / "runs" / f"{system}+tiny__Pendulum-v1__0.json").read_text())["provenance"]
        assert made_by[0]["algorithm"] == "CrossQ" and made_by[0]["sb3_contrib"]
    assert "| crossq+tiny__Pendulum-v1__0 | done | 200 |" in harness("status", *out[:2]).stdout
    table = harness("report", *out[:2]).stdout
    assert "| crossq_small+tiny |" in table and "| crossq+tiny |" in table


def test_an_interrupted_run_continues_from_its_checkpoint(tmp_path: Path) -> None:
    # killed once its first checkpoint is on disk, then run again: the run continues from there and
    # makes every online update and phase of the uninterrupted schedule, none twice
    # F = 100, N = 750, 50 random steps, an evaluation every 50 env steps
    settings = ["--systems", "speq", "--envs", "Pendulum-v1", "--seeds", "0", "--steps", "300", "--scale", "0.01"]
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", *settings]
    command += ["--eval-episodes", "1", "--eval-every", "50", "--out", str(tmp_path), "--threads", "1"]
    command += ["--set", "policy_kwargs=dict(net_arch=[32])", "--tag", "small"]  # the schedule is under test
    state = tmp_path / "checkpoints" / "speq+small__Pendulum-v1__0" / "state.json"
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while not state.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    first.kill()
    first.wait()
    csv_path = tmp_path / "runs" / "speq+small__Pendulum-v1__0.csv"
    assert state.exists() and not csv_path.exists(), "the run must be stopped after a checkpoint, before its end"
    saved = json.loads(state.read_text())["rows"]
    checkpointed = saved[-1]["env_steps"]
    assert 0 < checkpointed < 300
    # status: the run is in progress at its checkpoint, and --export writes its evaluations so far
    listed = harness("status", "--out", str(tmp_path), "--export", str(tmp_path / "so_far")).stdout
    assert f"| speq+small__Pendulum-v1__0 | in progress | {checkpointed:,} |" in listed, listed
    exported = rows(tmp_path / "so_far" / "speq+small__Pendulum-v1__0.csv")
    assert [(int(r["env_steps"]), float(r["mean_return"])) for r in exported] == [
        (r["env_steps"], r["mean_return"]) for r in saved
    ]

    subprocess.run(command, check=True, capture_output=True, timeout=900)
    assert "| speq+small__Pendulum-v1__0 | done | 300 |" in harness("status", "--out", str(tmp_path)).stdout
    run = rows(csv_path)
    assert int(run[-1]["env_steps"]) == 300
    assert int(run[-1]["gradient_steps"]) == dry_count("speq", 300, learning_starts=50, scale=0.01).total
    assert run[-1]["resumed_at"] == str(checkpointed)
    # the evaluations before the checkpoint are kept, none repeated: every 50 steps, and once more
    # after each phase (every F = 100 steps), and at the end after the last online update
    assert [int(r["env_steps"]) for r in run] == [50, 100, 100, 150, 200, 200, 250, 300, 300, 300]
    assert not state.parent.exists()  # a finished run leaves no checkpoint behind

    # what made the run, one entry per stretch: the commit, the libraries, the paths its updates took
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
    made_by = json.loads(csv_path.with_suffix(".json").read_text())["provenance"]
    assert [entry["from_env_steps"] for entry in made_by] == [0, checkpointed]
    for entry in made_by:
        assert entry["commit"] == head.stdout.strip() and isinstance(entry["dirty"], bool)
        assert entry["torch"] == torch_version() and entry["algorithm"] == "SPEQ"
        assert entry["phase_path"] == "fast" and entry["phase_compile"] is False  # N = 750 < 10,000
        assert entry["online_compile"] is False and entry["dropout_method"] == "sparse"
    assert made_by[-1]["phases_compiled"] == [False]
    table = harness("report", "--out", str(tmp_path)).stdout
    assert f"| {head.stdout.strip()[:12]}" in table and "speq+small__Pendulum-v1__0 from 0" in table


def torch_version() -> str:
    import torch

    return torch.__version__


def test_a_checkpoint_keeps_the_evaluation_envs_random_state(tmp_path: Path) -> None:
    """After a resume the evaluation episodes start where the uninterrupted run's would, not from the seed."""
    import gymnasium as gym

    run = harness_module("run")
    from sb3_speq import SPEQ

    model = SPEQ("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, learning_starts=10, seed=0)
    model.learn(20)
    eval_env = gym.make("Pendulum-v1")
    eval_env.reset(seed=0)
    for _ in range(3):  # evaluations so far
        eval_env.reset()
    run.save_checkpoint(tmp_path / "ckpt", model, {"rows": []}, eval_env)
    expected = eval_env.reset()[0]
    fresh = gym.make("Pendulum-v1")
    fresh.reset(seed=0)  # as train_run makes it again before a resume
    run.load_checkpoint(tmp_path / "ckpt", model, "cpu", fresh)
    np.testing.assert_array_equal(fresh.reset()[0], expected)


@pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="no SIGUSR1 on this platform")
def test_sigusr1_checkpoints_between_evaluations_and_the_run_trains_on(tmp_path: Path) -> None:
    # no evaluation before the end (every 1,000 env steps of 300), so the only checkpoint is the one
    # asked for; the run trains on after it, and a run started again from it makes the same schedule
    settings = ["--systems", "speq", "--envs", "Pendulum-v1", "--seeds", "0", "--steps", "300", "--scale", "0.01"]
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", *settings]
    command += ["--eval-episodes", "1", "--eval-every", "1000", "--out", str(tmp_path), "--threads", "1"]
    command += ["--set", "policy_kwargs=dict(net_arch=[32])", "--tag", "small"]
    state = tmp_path / "checkpoints" / "speq+small__Pendulum-v1__0" / "state.json"
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert first.stdout is not None
    assert "training from 0 env steps" in first.stdout.readline()  # printed once SIGUSR1 is handled
    first.send_signal(signal.SIGUSR1)
    deadline = time.monotonic() + 600
    while not state.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert state.exists(), "SIGUSR1 must save a checkpoint"
    assert first.wait(timeout=600) == 0, "the run must train on after the checkpoint"
    first.stdout.close()
    finished = rows(tmp_path / "runs" / "speq+small__Pendulum-v1__0.csv")
    assert int(finished[-1]["env_steps"]) == 300 and finished[-1]["resumed_at"] == ""

    # the checkpoint is gone with the finished run: ask for one again, kill the run, start it again
    (tmp_path / "runs" / "speq+small__Pendulum-v1__0.csv").unlink()
    second = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert second.stdout is not None and "training from 0" in second.stdout.readline()
    second.send_signal(signal.SIGUSR1)
    while not state.exists() and second.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    second.kill()
    second.wait()
    second.stdout.close()
    assert state.exists() and json.loads(state.read_text())["rows"] == []  # before any evaluation
    resumed = subprocess.run(command, check=True, capture_output=True, text=True, timeout=900)
    at = int(re.search(r"training from ([\d,]+) env steps", resumed.stdout)[1].replace(",", ""))  # type: ignore[index]
    assert 0 < at < 300
    run = rows(tmp_path / "runs" / "speq+small__Pendulum-v1__0.csv")
    assert run[-1]["resumed_at"] == str(at) and int(run[-1]["env_steps"]) == 300
    assert int(run[-1]["gradient_steps"]) == dry_count("speq", 300, learning_starts=50, scale=0.01).total


def refused(*args: str) -> str:
    """Run the harness, expect it to refuse before any run; return its error."""
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), *args]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode != 0, result.stdout
    return result.stderr


def test_changed_settings_refuse_to_resume_or_skip(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path), "--threads", "1"]
    variant = ["--systems", "speq", "--tag", "small", *COMMON, *out]
    harness("run", "--set", "policy_kwargs=dict(net_arch=[16])", *variant)
    recorded = json.loads((tmp_path / "runs" / "speq+small__Pendulum-v1__0.json").read_text())
    assert recorded["preset"] == "speq" and "net_arch" in recorded["overrides"] and recorded["steps"] == 200
    # the same tag with other settings: neither skipped as done nor resumed, and it says why
    error = refused("run", "--set", "policy_kwargs=dict(net_arch=[8])", *variant)
    assert "speq+small__Pendulum-v1__0" in error and "other settings" in error and "net_arch" in error
    assert "other settings" in refused(
        "run", "--set", "policy_kwargs=dict(net_arch=[16])", *variant[:-6], "--steps", "400", *COMMON[6:], *out
    )
    assert "(done)" in harness("run", "--set", "policy_kwargs=dict(net_arch=[16])", *variant).stdout


def test_bad_sets_and_tags_are_refused_before_any_run(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path), "--threads", "1", *COMMON]
    assert "the harness sets seed itself (--seeds)" in refused("run", "--set", "seed=3", "--tag", "s", *out)
    assert "--tag" in refused("run", "--systems", "speq", "--tag", "a/b", *out)
    assert "--tag" in refused("run", "--systems", "speq", "--tag", "a b", *out)
    assert "is not a Python literal" in refused("run", "--set", "policy_kwargs=dict(net_arch=", "--tag", "t", *out)
    # SB3's SAC has no early_stopping: refused before the speq run listed first has started
    error = refused("run", "--systems", "speq", "sac", "--set", "early_stopping=None", "--tag", "t", *out)
    assert "--systems sac" in error and "early_stopping" in error
    # every check the constructors run, before the first run: SPEQ's own, and the SB3 arguments SAC takes unchecked
    for setting, message in (
        ("stabilization_steps=-1", "stabilization_steps must be an integer >= 0, got -1"),
        ("early_stopping=dict(patience=0)", "early_stopping.patience must be an integer >= 1, got 0"),
        ("online_compile=maybe", "online_compile must be one of (True, False, 'auto'), got 'maybe'"),
    ):
        assert message in refused("run", "--systems", "speq", "--set", setting, "--tag", "t", *out)
    assert "batch_size must be an integer >= 1, got 0" in refused(
        "run", "--systems", "sac", "--set", "batch_size=0", "--tag", "t", *out
    )
    assert not (tmp_path / "runs").exists() and not (tmp_path / "checkpoints").exists()


def test_the_aggregate_compares_the_systems_on_the_envs_every_one_ran(tmp_path: Path) -> None:
    # SAC on A and B, SPEQ on A only: B would give SAC a normalised 1.0 that SPEQ cannot have
    (tmp_path / "runs").mkdir()
    header = "system,env,seed,scale,budget_of,env_steps,gradient_steps,wall_seconds,mean_return,std_return,phases,resumed_at"
    for system, env, score in [("sac", "A-v0", 100.0), ("sac", "B-v0", 50.0), ("speq", "A-v0", 200.0)]:
        row = f"{system},{env},0,1.0,,1000,3000,60.0,{score},0.0,0,"
        (tmp_path / "runs" / f"{system}__{env}__0.csv").write_text(f"{header}\n{row}\n")
    table = harness("report", "--out", str(tmp_path)).stdout
    assert "envs: A-v0; left out of the aggregate, not run by every system: B-v0" in table
    assert re.search(r"\| sac \| 3,000 \| 1\.0 \| 100\.0 \| 0\.50 \[0\.50, 0\.50\] \| 1 \|", table), table
    assert re.search(r"\| speq \| 3,000 \| 1\.0 \| 200\.0 \| 1\.00 \[1\.00, 1\.00\] \| 1 \|", table), table


def test_the_sawtooth_is_counted_per_phase_window_against_the_runs_without_phases(tmp_path: Path) -> None:
    # SPEQ's phases at 10k, 20k, 30k: windows (10k, 20k) and (20k, 30k), from the return right after each phase
    (tmp_path / "runs").mkdir()
    (tmp_path / "phases").mkdir()
    header = "system,env,seed,scale,budget_of,env_steps,gradient_steps,wall_seconds,mean_return,std_return,phases,resumed_at"
    evaluations = {
        "speq": [(5, 1), (10, 10), (10, 12), (15, 20), (20, 15), (20, 16), (25, 14), (30, 30), (30, 31)],
        "sac": [(5, 1), (10, 5), (15, 4), (20, 6), (25, 8), (30, 9)],
    }
    for system, points in evaluations.items():
        rows = [f"{system},A-v0,0,1.0,,{k * 1000},{k * 1000},1.0,{score},0.0,0," for k, score in points]
        (tmp_path / "runs" / f"{system}__A-v0__0.csv").write_text("\n".join([header, *rows]) + "\n")
    phases = ["phase,env_steps,return_before,return_after", "1,10000,10,12", "2,20000,15,16", "3,30000,30,31"]
    (tmp_path / "phases" / "speq__A-v0__0.csv").write_text("\n".join(phases) + "\n")
    table = harness("report", "--out", str(tmp_path)).stdout
    # SPEQ: 12 -> 20 rises, then 15 falls back; 16 -> 14 does not rise. SAC: 5 -> 4 no; 6 -> 8 rises, 9 does not fall
    assert "| A-v0 | speq | 2 | 1 of 2 | 1 of 2 |" in table, table
    assert "| A-v0 | sac | 2 | 1 of 2 | 0 of 2 |" in table, table


HEADER = "system,env,seed,scale,budget_of,env_steps,gradient_steps,wall_seconds,mean_return,std_return,phases,resumed_at"


def write_runs(out: Path, runs: dict[tuple[str, str, int], list[tuple[int, int, float, int]]]) -> None:
    """CSVs of finished runs: (system, env, seed) -> [(env steps, gradient steps, return, phases), ...]."""
    (out / "runs").mkdir(parents=True, exist_ok=True)
    for (system, env, seed), points in runs.items():
        lines = [f"{system},{env},{seed},1.0,,{k},{g},60.0,{score},0.0,{p}," for k, g, score, p in points]
        (out / "runs" / f"{system}__{env}__{seed}.csv").write_text("\n".join([HEADER, *lines]) + "\n")


def test_one_score_rule_sample_std_and_the_claim_against_droq(tmp_path: Path) -> None:
    # SPEQ evaluates its final actor twice at 100k (before and after its last phase): the score is the
    # last evaluation, 'mean at end' the mean of both; +- is the sample std (ddof = 1)
    # gradient steps as the paper's schedule makes them: 3 per online step, 2 x 75,000 per phase; DroQ 41
    mid, before = (50_000, 135_000 + 4 * 150_000, 10.0, 4), (100_000, 285_000 + 9 * 150_000)
    runs = {
        ("speq", "A-v0", 0): [mid, (*before, 100.0, 9), (100_000, 1_785_000, 200.0, 10)],
        ("speq", "A-v0", 1): [mid, (*before, 300.0, 9), (100_000, 1_785_000, 400.0, 10)],
        ("speq_no_phases", "A-v0", 0): [(100_000, 285_000, 150.0, 0)],
        ("speq_no_phases", "A-v0", 1): [(100_000, 285_000, 250.0, 0)],
        ("sac", "A-v0", 0): [(100_000, 285_000, 50.0, 0)],
        ("sac", "A-v0", 1): [(100_000, 285_000, 150.0, 0)],
        ("droq", "A-v0", 0): [(100_000, 3_895_000, 300.0, 0)],
        ("droq", "A-v0", 1): [(100_000, 3_895_000, 300.0, 0)],
        # one seed of the control on B: no interval for a difference with it
        ("speq", "B-v0", 0): [(100_000, 1_785_000, 500.0, 10)],
        ("speq", "B-v0", 1): [(100_000, 1_785_000, 700.0, 10)],
        ("speq_no_phases", "B-v0", 0): [(100_000, 285_000, 100.0, 0)],
    }
    write_runs(tmp_path, runs)
    # minutes measured alike: 1 ms a random step, 2 ms an online step (DroQ 8), 1 ms a phase update
    timing = [
        {
            "system": s,
            "env": "A-v0",
            "t_random": 1.0,
            "t_online": 8.0 if s == "droq" else 2.0,
            "t_update": 1.0 if s == "speq" else 0.0,
            "compile": 60.0 if s == "speq" else 0.0,
        }
        for s in ("sac", "speq_no_phases", "speq", "droq")
    ]
    (tmp_path / "minutes.json").write_text(json.dumps({"rows": timing}))
    table = harness("report", "--out", str(tmp_path), "--minutes", str(tmp_path / "minutes.json")).stdout
    # scores 200 and 400: mean 300, sample std 141.4 (the population std would be 100.0)
    assert "| A-v0 | speq | 0, 1 | 1,785,000 | " in table and "| 300.0 +- 141.4 | 250.0 +- 141.4 |" in table, table
    # minutes: 5,000 random ms + 95,000 x 2 ms + 10 phases x 75,000 x 1 ms, + 1 minute of compiling
    speq_minutes = (5_000 + 95_000 * 2 + 750_000) / 60_000 + 1
    droq_minutes = (5_000 + 95_000 * 8) / 60_000
    assert f"| A-v0 | speq | 0, 1 | 1,785,000 | {speq_minutes:,.1f} |" in table, table
    assert f"| A-v0 | droq | 0, 1 | 3,895,000 | {droq_minutes:,.1f} | 300.0 +- 0.0 |" in table, table
    ratio = f"| measured | {1_785_000 / 3_895_000:.2f} | {speq_minutes / droq_minutes:.2f} | {300 / 300:.2f} |"
    assert "| the paper (Table 1, 300k, 4 envs) | 0.44 | 0.48 | 1.01 |" in table and ratio in table, table
    # what the phases add over the critics alone, and the critics over SAC: differences of the mean scores
    assert "| A-v0 | phases: speq - speq_no_phases | 100.0 |" in table, table
    assert "| A-v0 | critics: speq_no_phases - sac | 100.0 |" in table, table
    # SPEQ against DroQ at equal env steps: 300 against 300, an interval from SPEQ's two seeds (DroQ's are equal)
    assert "| A-v0 | against DroQ: speq - droq | 0.0 | [-100.0, 100.0] |" in table, table
    assert "What the phases and the critics add, and SPEQ against DroQ (" in table, table
    assert "| B-v0 | phases: speq - speq_no_phases | 500.0 | none: one seed of speq_no_phases |" in table, table
    # the aggregate: every system on A only; the two that ran A and B also over both (each normalised by
    # the best mean on its env: speq's 300 on A, 600 on B)
    assert "envs: A-v0; left out of the aggregate, not run by every system: B-v0" in table, table
    everywhere = table.split("The systems that ran every env (speq_no_phases, speq), over all of them:")[1]
    # speq: 200/300, 400/300, 500/600, 700/600: the middle two are 0.83 and 1.17, their mean 1.00
    assert re.search(r"\| speq \| 1,785,000 \| [\w.]+ \| [-\d.,+ ]+ \| 1.00 \[[\d.]+, [\d.]+\] \| 4 \|", everywhere), (
        everywhere
    )
    assert (tmp_path / "figures" / "score_vs_minutes.png").stat().st_size > 10_000


def test_a_tagged_variant_gets_the_differences_among_its_own_systems(tmp_path: Path) -> None:
    # SPEQ and SAC on a tagged env variant (--env-set ... --tag nc) beside the plain runs: speq+nc - sac+nc
    # is reported beside speq - sac, never speq+nc against the plain sac
    final = {"speq": (200.0, 400.0), "sac": (100.0, 150.0), "speq+nc": (500.0, 700.0), "sac+nc": (50.0, 250.0)}
    runs = {
        (system, "A-v0", seed): [(100_000, 1_785_000 if "speq" in system else 285_000, score, 0)]
        for system, scores in final.items()
        for seed, score in enumerate(scores)
    }
    write_runs(tmp_path, runs)
    table = harness("report", "--out", str(tmp_path)).stdout
    assert "| A-v0 | both: speq - sac | 175.0 |" in table, table
    assert "| A-v0 | both (nc): speq+nc - sac+nc | 450.0 | [250.0, 650.0] |" in table, table
    assert "speq+nc - sac |" not in table and "speq - sac+nc" not in table, table


def test_the_phase_variants_are_compared_per_seed(tmp_path: Path) -> None:
    # fixed N = 75,000 (10 phases) against a tagged N = 25,000; SAC and DroQ (20 critic updates per env step,
    # gradient steps far beyond UTD 1's) make no phases and stay out of the table
    online = 3 * 95_000
    runs = {
        ("speq", "A-v0", 0): [(100_000, online + 2 * 750_000, 200.0, 10)],
        ("speq", "A-v0", 1): [(100_000, online + 2 * 750_000, 400.0, 10)],
        ("speq+n25k", "A-v0", 0): [(100_000, online + 2 * 250_000, 300.0, 10)],
        ("speq+n25k", "A-v0", 1): [(100_000, online + 2 * 250_000, 100.0, 10)],
        ("sac", "A-v0", 0): [(100_000, online, 50.0, 0)],
        ("droq", "A-v0", 0): [(100_000, 41 * 95_000, 300.0, 0)],
        # a stop rule's run, which end_to_end.py does not time: timed as SPEQ per phase update
        ("speq_adaptive", "A-v0", 0): [(100_000, online + 2 * 100_000, 250.0, 10)],
    }
    write_runs(tmp_path, runs)
    timing = [{"system": "speq", "env": "A-v0", "t_random": 1.0, "t_online": 2.0, "t_update": 1.0, "compile": 0.0}]
    (tmp_path / "minutes.json").write_text(json.dumps({"rows": timing}))
    table = harness("report", "--out", str(tmp_path), "--minutes", str(tmp_path / "minutes.json")).stdout
    variants = table.split("A-v0: the systems with phases, per seed")[1]
    # minutes: 5,000 random ms + 95,000 x 2 ms + the phase updates x 1 ms
    full, short, rule = ((5_000 + 190_000 + updates) / 60_000 for updates in (750_000, 250_000, 100_000))
    assert f"| speq | 1 | 750,000 | 1,785,000 | {full:.1f} | 400.0 |" in variants, variants
    assert f"| speq+n25k | 0 | 250,000 | 785,000 | {short:.1f} | 300.0 |" in variants, variants
    assert f"| speq_adaptive | 0 | 100,000 | 485,000 | {rule:.1f} | 250.0 |" in variants, variants
    # the mean +- sample std over the seeds: 200 and 400 give 300 +- 141.4
    assert f"| speq | mean of 2 | 750,000 +- 0 | 1,785,000 +- 0 | {full:.1f} +- 0.0 | 300.0 +- 141.4 |" in variants
    assert f"| speq+n25k | mean of 2 | 250,000 +- 0 | 785,000 +- 0 | {short:.1f} +- 0.0 | 200.0 +- 141.4 |" in variants
    assert "| sac |" not in variants.split("\n\n")[1] and "| droq |" not in variants.split("\n\n")[1], variants


def test_the_iqm_bootstrap_resamples_seeds_within_each_env() -> None:
    stats = harness_module("stats")
    # every env keeps its three seeds in each resample, so the mean over envs A (all 0) and B (all 1) is 0.5
    # in every resample; pooled, a resample could draw six runs of one env
    groups = [np.zeros(3), np.ones(3)]
    assert stats.bootstrap_ci(groups, np.mean) == (0.5, 0.5)
    lo, hi = stats.bootstrap_ci([np.concatenate(groups)], np.mean)
    assert lo < 0.3 and hi > 0.7
    assert np.isnan(stats.sample_std([1.0])) and stats.sample_std([1.0, 3.0]) == np.sqrt(2.0)


def test_tagged_variants_are_ordered_by_name_whatever_the_hash_seed() -> None:
    records = harness_module("records")
    # the paper's systems in the paper's order, then the variants by name (not by a set's iteration order)
    systems = {"speq_adaptive+warmup35k", "speq", "speq+n25k", "sac", "droq"}
    ranked = sorted(systems, key=records.system_rank)
    assert ranked == ["sac", "droq", "speq", "speq+n25k", "speq_adaptive+warmup35k"]


def test_the_external_anchors_are_drawn_and_tabled_as_other_code(tmp_path: Path) -> None:
    """``report --anchors``: the archive's SAC, DroQ and CrossQ at the runs' last env step, beside this package's SAC."""
    runs = {
        ("sac", "Hopper-v5", seed): [(5_000, 0, 20.0, 0), (100_000, 190_000, value, 0)]
        for seed, value in enumerate([900.0, 1_000.0])
    }
    write_runs(tmp_path, runs)
    anchors = ROOT / "benchmarks" / "anchors" / "simbav2_archive_v4_300k.csv"
    harness("report", "--out", str(tmp_path), "--anchors", str(anchors))
    table = (tmp_path / "table1.md").read_text()
    # the anchors' README table: 10 seeds each, evaluations within +-10k env steps averaged
    assert "| Hopper-v5 | Hopper-v4 | 1,103 +- 388 (10) | 1,813 +- 942 (10) | 2,695 +- 247 (10) | 950 +- 71 (2) |" in table
    assert "other code, not this package's" in table
    assert (tmp_path / "figures" / "overview_Hopper-v5.png").stat().st_size > 10_000
    assert "--anchors: no file" in refused("report", "--out", str(tmp_path), "--anchors", str(tmp_path / "none.csv"))


def test_a_tagged_variant_alone_still_gets_its_own_differences(tmp_path: Path) -> None:
    runs = {
        (f"{system}+n64", "A-v0", seed): [(100, 10, value + seed, 1)]
        for system, value in (("sac", 10.0), ("speq", 50.0))
        for seed in range(2)
    }
    write_runs(tmp_path, runs)
    harness("report", "--out", str(tmp_path))
    assert "| A-v0 | both (n64): speq+n64 - sac+n64 | 40.0 |" in (tmp_path / "table1.md").read_text()


def test_the_normalised_iqm_leaves_out_envs_whose_returns_are_not_positive(tmp_path: Path) -> None:
    runs = {("sac", "P-v0", 0): [(100, 10, -800.0, 0)], ("speq", "P-v0", 0): [(100, 10, -200.0, 0)]}
    runs |= {("sac", "A-v0", 0): [(100, 10, 50.0, 0)], ("speq", "A-v0", 0): [(100, 10, 100.0, 0)]}
    write_runs(tmp_path, runs)
    harness("report", "--out", str(tmp_path))
    summary = json.loads((tmp_path / "summary.json").read_text())
    # on A-v0 alone: SPEQ is the best (1.0), SAC half of it; Pendulum-like negative returns would invert the ratio
    assert summary["speq"]["iqm"] == 1.0 and summary["sac"]["iqm"] == 0.5
    assert "Left out of the normalised IQM (a mean score not above 0): P-v0." in (tmp_path / "table1.md").read_text()
    write_runs(tmp_path, {k: v for k, v in runs.items() if k[1] == "P-v0"})
    (tmp_path / "runs" / "sac__A-v0__0.csv").unlink()
    (tmp_path / "runs" / "speq__A-v0__0.csv").unlink()
    harness("report", "--out", str(tmp_path))
    assert "n/a: no env with positive mean scores" in (tmp_path / "table1.md").read_text()


def test_an_unknown_budget_system_is_a_parser_error(tmp_path: Path) -> None:
    error = refused("run", "--systems", "sac", "--budget-of", "bogus", *COMMON, "--out", str(tmp_path))
    assert "--budget-of: unknown system 'bogus'" in error and not (tmp_path / "runs").exists()


def test_runs_that_made_no_update_yet_are_reported_on_a_linear_axis(tmp_path: Path) -> None:
    write_runs(tmp_path, {("sac", "A-v0", seed): [(50, 0, -10.0 - seed, 0), (100, 0, -9.0, 0)] for seed in range(2)})
    harness("report", "--out", str(tmp_path))  # a log axis over no positive gradient step failed the report
    assert (tmp_path / "figures" / "figure1_score_vs_gradient_steps.png").exists()


def test_status_of_an_empty_folder_and_a_save_model_path_that_is_a_file(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert f"no runs under {tmp_path / 'empty'}" in harness("status", "--out", str(tmp_path / "empty")).stdout
    (tmp_path / "a_file").write_text("x")
    error = refused("run", "--systems", "sac", *COMMON, "--save-model", str(tmp_path / "a_file"), "--out", str(tmp_path))
    assert "--save-model:" in error and "is a file, not a folder" in error and not (tmp_path / "runs").exists()


def test_differences_carry_welchs_interval_beside_the_bootstrap(tmp_path: Path) -> None:
    """Three seeds a side: the percentile bootstrap can exclude 0 where Welch's t interval, which covers, does not."""
    scores = {"speq": [1_000.0, 2_500.0, 3_000.0], "sac": [500.0, 800.0, 650.0]}
    write_runs(
        tmp_path, {(s, "A-v0", seed): [(100, 10, v, 0)] for s, values in scores.items() for seed, v in enumerate(values)}
    )
    harness("report", "--out", str(tmp_path))
    row = next(line for line in (tmp_path / "table1.md").read_text().splitlines() if "both: speq - sac" in line)
    cells = [cell.strip() for cell in row.strip().strip("|").split("|")]
    bootstrap, welch = (cell.strip("[]").split(", ") for cell in cells[3:5])
    from scipy import stats

    expected = stats.ttest_ind(scores["speq"], scores["sac"], equal_var=False).confidence_interval(0.95)
    low, high = (float(v.replace(",", "")) for v in welch)
    assert low == pytest.approx(expected.low, abs=0.06) and high == pytest.approx(expected.high, abs=0.06)
    assert low < 0 < high
    assert float(bootstrap[0].replace(",", "")) > 0  # the bootstrap's claim is stronger than three seeds allow


def test_runs_kept_from_before_the_mask_fix_are_compared_with_their_replacements(tmp_path: Path) -> None:
    new = {("speq", "A-v0", seed): [(100, 10, value, 1)] for seed, value in enumerate([300.0, 350.0, 400.0])}
    old = {("speq", "A-v0", seed): [(100, 10, value, 1)] for seed, value in enumerate([200.0, 260.0, 230.0])}
    old[("droq", "A-v0", 0)] = [(100, 10, 100.0, 0)]  # no replacement: not compared
    write_runs(tmp_path, new)
    write_runs(tmp_path / "before_mask_fix", old)
    harness("report", "--out", str(tmp_path))
    table = (tmp_path / "table1.md").read_text().split("Before and after the dropout-mask fix")[1]
    from scipy import stats

    welch = stats.ttest_ind([300.0, 350.0, 400.0], [200.0, 260.0, 230.0], equal_var=False).confidence_interval(0.95)
    assert f"| A-v0 | speq | 230.0 +- 30.0 (3) | 350.0 +- 50.0 (3) | 120.0 | [{welch.low:,.1f}, {welch.high:,.1f}] |" in table
    assert "| droq |" not in table


#: a short SB3 SAC run of the harness, for the refusals below
SAC_RUN = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", "--envs", "Pendulum-v1", "--seeds", "0"]
SAC_RUN += ["--steps", "100", "--scale", "0.02", "--eval-episodes", "1", "--threads", "1", "--systems", "sac"]


def sac_run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SAC_RUN, *args], capture_output=True, text=True, timeout=600, check=False)


def test_the_harness_names_what_changed_and_compares_values(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path)]
    done = sac_run("--env-set", "max_episode_steps=50", "--tag", "t", *out)
    assert done.returncode == 0, done.stderr[-2000:]
    # every evaluation on a Monitor-wrapped env: SB3's warning is not printed
    assert "not wrapped with a ``Monitor``" not in done.stderr
    again = sac_run("--tag", "t", *out)
    assert again.returncode != 0 and "env_kwargs" in again.stderr and "{}" not in again.stderr, again.stderr[-2000:]

    pk = ["--systems", "sac", "--tag", "p", *out]
    first = sac_run("--set", "policy_kwargs=dict(net_arch=[8], log_std_init=-3)", *pk)
    assert first.returncode == 0, first.stderr[-2000:]
    recorded = json.loads((tmp_path / "runs" / "sac+p__Pendulum-v1__0.json").read_text())
    assert "use_sde" not in recorded["overrides"]  # what the user passed, not what SB3 added to it
    # the same values with the keys in another order: the same run, skipped as done
    same = sac_run("--set", "policy_kwargs=dict(log_std_init=-3, net_arch=[8])", *pk)
    assert same.returncode == 0 and "(done)" in same.stdout, same.stderr[-2000:]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--eval-episodes", "0"], "--eval-episodes must be at least 1, got 0"),
        (["--seeds", "-1"], "--seeds must be integers >= 0, got [-1]"),
        (["--eval-every", "0"], "--eval-every must be at least 1, got 0"),
        (["--envs", "NoSuchEnv-v0"], "--envs NoSuchEnv-v0: Environment `NoSuchEnv` doesn't exist"),
    ],
)
def test_the_harness_refuses_bad_counts_and_envs_before_any_run(flags: list[str], message: str, tmp_path: Path) -> None:
    result = sac_run(*flags, "--out", str(tmp_path))
    assert result.returncode != 0 and message in result.stderr and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "runs").exists()


def test_the_report_refuses_a_missing_minutes_file(tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "report", "--out", str(tmp_path)]
    result = subprocess.run([*command, "--minutes", "nope.json"], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2 and "--minutes: no file nope.json" in result.stderr


def test_against_crossq_at_equal_env_steps_and_at_equal_minutes(tmp_path: Path) -> None:
    # SPEQ evaluates twice at 50k (before and after a phase, 5 minutes apart); CrossQ reaches 100k in 30 minutes
    versus, stats = harness_module("versus"), harness_module("stats")
    curves = {
        ("speq", 0): [(50_000, 20.0, 100.0), (50_000, 25.0, 150.0), (100_000, 60.0, 300.0)],
        ("speq", 1): [(50_000, 20.0, 100.0), (50_000, 25.0, 150.0), (100_000, 60.0, 500.0)],
        ("crossq_small", 0): [(50_000, 10.0, 200.0), (100_000, 30.0, 400.0)],
        ("crossq_small", 1): [(50_000, 10.0, 200.0), (100_000, 30.0, 600.0)],
    }
    rows = [
        {"system": s, "env": "A-v0", "seed": seed, "env_steps": steps, "gradient_steps": steps, "minutes": m, "mean_return": r}
        for (s, seed), points in curves.items()
        for steps, m, r in points
    ]
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "speq__A-v0__1.json").write_text(json.dumps({"provenance": [{"commit": "abc"}]}))
    table = "\n".join(versus.versus_table(tmp_path, rows, stats.final_rows(rows), "minutes (measured alike)"))
    # SPEQ's seed 0 recorded no provenance: made before the dropout-mask fix, which changes SPEQ; CrossQ has none
    assert "| A-v0 | speq | 0, 1 | 100,000 | 60.0 | 400.0 +- 141.4 | 1 of 2 |" in table, table
    assert "| A-v0 | crossq_small | 0, 1 | 100,000 | 30.0 | 500.0 +- 141.4 | - |" in table, table
    assert "| A-v0 | SPEQ against CrossQ at width 256: speq - crossq_small | -100.0 |" in table, table
    # within CrossQ's 30 minutes SPEQ's last evaluation is the one after its phase at 50k: 150 against 500
    assert "| A-v0 | speq - crossq_small | 30.0 | 150.0 | 500.0 | -350.0 |" in table, table
    assert versus.versus_table(tmp_path, rows[:6], stats.final_rows(rows[:6]), "m") == []
    # a tagged variant's systems among their own, and no equal minutes from the runs' own wall clocks
    tagged = [{**r, "system": r["system"] + "+nc"} for r in rows]
    table = "\n".join(
        versus.versus_table(tmp_path, rows + tagged, stats.final_rows(rows + tagged), "wall minutes", measured=False)
    )
    assert "| A-v0 | SPEQ against CrossQ at width 256: speq+nc - crossq_small+nc | -100.0 |" in table, table
    assert "speq - crossq_small+nc" not in table and "The same pairs at equal minutes" not in table, table


def test_the_phase_diagnostics_put_crossq_s_critics_beside_speq_s(tmp_path: Path) -> None:
    versus = harness_module("versus")
    (tmp_path / "phases").mkdir()
    header = "phase,env_steps,normalized_q_bias_before,normalized_q_bias_after,critic_loss_start,critic_loss_end\n"
    phases = {
        "speq__A-v0__0": ["1,10000,-0.2,-0.1,4.0,2.0", "2,20000,-0.4,-0.3,6.0,4.0"],
        "speq__A-v0__1": ["1,10000,-0.2,-0.1,4.0,2.0", "2,20000,-0.2,-0.1,8.0,6.0"],
    }
    for name, lines in phases.items():
        (tmp_path / "phases" / f"{name}.csv").write_text(header + "\n".join(lines) + "\n")
    assert versus.phase_diagnostics_table(tmp_path) == []  # only SPEQ's critics: nothing to put beside them
    (tmp_path / "phases" / "speq_crossq__A-v0__0.csv").write_text(header + "1,10000,0.5,1.5,1.0,3.0\n")
    table = "\n".join(versus.phase_diagnostics_table(tmp_path))
    # SPEQ: the mean over its four phases, then its last phases' mean over the two seeds
    assert "| speq | A-v0 | 2 | 2.0 | -0.250 | -0.150 | 5.500 | 3.500 | -0.300 | -0.200 | 7.000 | 5.000 |" in table, table
    assert "| speq_crossq | A-v0 | 1 | 1.0 | 0.500 | 1.500 | 1.000 | 3.000 | 0.500 | 1.500 | 1.000 | 3.000 |" in table, table
