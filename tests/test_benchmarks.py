"""The speed benchmarks run and print what they measured (tiny sizes; the numbers are not checked)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> str:
    result = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def test_stabilization_speed_runs(tmp_path: Path) -> None:
    out = tmp_path / "speed.json"
    stdout = _run(
        "benchmarks/stabilization_speed.py",
        "--problems",
        "hopper",
        "--buffer-size",
        "2000",
        "--updates",
        "20",
        "--repeats",
        "1",
        "--no-compile",
        "--threads",
        "1",
        "--json",
        str(out),
    )
    assert "| hopper (11/3) |" in stdout
    row = json.loads(out.read_text())["results"][0]
    assert row["reference_ms"] > 0 and row["eager_ms"] > 0


def test_phase_breakdown_runs() -> None:
    stdout = _run("benchmarks/phase_breakdown.py", "--eager", "--updates", "20", "--threads", "1")
    assert "| Adam.step() |" in stdout and "ms per update" in stdout


def test_check_share_runs() -> None:
    stdout = _run("benchmarks/check_share.py", "--buffers", "2000", "--updates", "2000", "--repeats", "1")
    assert "buffer 2,000: 2,000 updates, 2 checks" in stdout and "share of the phase's time median" in stdout


def test_end_to_end_times_every_system_and_scales_it_by_its_formula(tmp_path: Path) -> None:
    stdout = _run(
        "benchmarks/end_to_end.py",
        "--envs",
        "Pendulum-v1",
        "--random-steps",
        "20",
        "--online-steps",
        "20",
        "--chunks",
        "2",
        "--phase-updates",
        "20",
        "--phase-compile",
        "off",
        "--out",
        str(tmp_path),
    )
    assert "| Pendulum-v1 | droq |" in stdout and (tmp_path / "minutes.md").exists()
    rows = {r["system"]: r for r in json.loads((tmp_path / "minutes.json").read_text())["rows"]}
    assert set(rows) == {"sac", "speq_no_phases", "speq", "droq"}
    assert rows["droq"]["gradient_steps_per_online_step"] == 20 and rows["sac"]["t_update"] == 0.0
    speq = rows["speq"]
    assert speq["t_update"] > 0
    # 5,000 random steps, 95,000 online ones and 10 phases of 75,000 updates, in minutes
    expected = (5_000 * speq["t_random"] + 95_000 * speq["t_online"] + 750_000 * speq["t_update"]) / 60_000
    assert abs(speq["minutes_100k"] - expected - speq["compile"] / 60) < 1e-9
    assert rows["droq"]["t_online"] > rows["sac"]["t_online"]  # 20 critic updates a step against 1
    # DroQ's online loss runs compiled ("auto" at UTD 20), its compilation counted once; SPEQ's UTD 1 is eager
    droq = rows["droq"]
    assert droq["online_compiled"] and not speq["online_compiled"] and droq["compile"] > 0
    expected = (5_000 * droq["t_random"] + 95_000 * droq["t_online"]) / 60_000 + droq["compile"] / 60
    assert abs(droq["minutes_100k"] - expected) < 1e-9
    # the summary: a row per env, the mean, SPEQ's mean against each; --tables-from writes the same files again
    summary = (tmp_path / "summary.md").read_text().splitlines()
    assert summary[0] == "| env | `sac` | `speq_no_phases` | `speq` | `droq` |"
    assert summary[-1].startswith("| SPEQ's mean / this mean |") and summary[-1].split(" | ")[3] == "1.00"
    assert f"{speq['minutes_100k']:,.0f} ({speq['minutes_300k']:,.0f})" in summary[2]
    _run("benchmarks/end_to_end.py", "--tables-from", str(tmp_path / "minutes.json"), "--out", str(tmp_path / "again"))
    for name in ("minutes.md", "summary.md", "minutes.json"):
        assert (tmp_path / "again" / name).read_text() == (tmp_path / name).read_text(), name


def test_end_to_end_times_crossq_through_sb3_contribs_class_with_and_without_phases(tmp_path: Path) -> None:
    args = ["--envs", "Pendulum-v1", "--random-steps", "20", "--online-steps", "20", "--chunks", "2"]
    systems = ["--systems", "sac", "crossq_small", "speq_crossq", "--phase-updates", "20"]
    stdout = _run("benchmarks/end_to_end.py", *args, *systems, "--out", str(tmp_path))
    data = json.loads((tmp_path / "minutes.json").read_text())
    rows = {r["system"]: r for r in data["rows"]}
    crossq = rows["crossq_small"]
    assert crossq["t_online"] > 0 and crossq["t_update"] == 0.0 and not crossq["online_compiled"]
    expected = (5_000 * crossq["t_random"] + 95_000 * crossq["t_online"]) / 60_000
    assert abs(crossq["minutes_100k"] - expected) < 1e-9
    # the phases on CrossQ's critics: timed as SPEQ's, 10 phases of 75,000 updates per 100k env steps
    phased = rows["speq_crossq"]
    assert phased["t_update"] > 0 and phased["gradient_steps_per_online_step"] == 1
    expected = (5_000 * phased["t_random"] + 95_000 * phased["t_online"] + 750_000 * phased["t_update"]) / 60_000
    assert abs(phased["minutes_100k"] - expected - phased["compile"] / 60) < 1e-9
    assert "| Pendulum-v1 | speq_crossq |" in stdout


def test_convergence_study_runs_from_checkpoints_to_its_report(tmp_path: Path) -> None:
    # the speq preset at scale 0.02 (F = 200, 100 random steps): a checkpoint at 200, before its phase
    out = ["--env", "Pendulum-v1", "--out", str(tmp_path)]
    _run("benchmarks/convergence_study.py", "checkpoints", *out, "--at", "200", "--scale", "0.02", "--every", "100")
    assert (tmp_path / "checkpoints" / "Pendulum-v1__0__200.zip").exists()
    at = ["--at", "200", "--n", "100", "200"]
    phase = ["--phase", "300", "--check-freq", "100", "--lags", "2"]
    stdout = _run("benchmarks/convergence_study.py", "signals", *out, *at, *phase)
    assert "Pendulum-v1 200: 300 updates, change " in stdout
    signals = json.loads((tmp_path / "signals__Pendulum-v1__0__200.json").read_text())
    assert [row["updates"] for row in signals["rows"]] == [0, 100, 200, 300]
    assert all(row["change"] > 0 for row in signals["rows"][1:])
    # the change against two checks back: none until there are two checks behind
    lagged = [row["change_lag2"] for row in signals["rows"]]
    assert math.isnan(lagged[0]) and math.isnan(lagged[1]) and all(value > 0 for value in lagged[2:])
    # the returns start from the critics after 100 and after 200 updates of that one phase
    short = ["--online-steps", "50", "--episodes", "1", "--repeats", "2"]
    stdout = _run("benchmarks/convergence_study.py", "returns", *out, *at, *short)
    returns = json.loads((tmp_path / "returns__Pendulum-v1__0__200.json").read_text())
    assert [row["n"] for row in returns["rows"]] == [100, 200]
    # two seeded continuations per N: their mean and sample std
    for row in returns["rows"]:
        assert len(row["returns"]) == 2 and row["return"] == pytest.approx(np.mean(row["returns"]))
        assert row["std"] == pytest.approx(np.std(row["returns"], ddof=1))
    # interrupted after N = 100: a rerun keeps that N's row and runs only N = 200
    (tmp_path / "returns__Pendulum-v1__0__200.json").unlink()
    kept = {**returns["rows"][0], "return": -1.0, "returns": [-1.0, -1.0]}
    (tmp_path / "returns__Pendulum-v1__0__200.partial.json").write_text(json.dumps([kept]))
    stdout = _run("benchmarks/convergence_study.py", "returns", *out, *at, *short)
    assert "N = 100 is in" in stdout and "N = 200, repeat 1" in stdout and "N = 100, repeat" not in stdout
    again = json.loads((tmp_path / "returns__Pendulum-v1__0__200.json").read_text())
    assert [row["n"] for row in again["rows"]] == [100, 200] and again["rows"][0]["return"] == -1.0
    assert again["rows"][1]["returns"] == returns["rows"][1]["returns"]  # seeded: the same continuation
    assert not (tmp_path / "returns__Pendulum-v1__0__200.partial.json").exists()
    stdout = _run("benchmarks/convergence_study.py", "report", *out, "--n", "100", "200")
    assert "| Pendulum-v1 | 200 |" in stdout
    assert "| change over 100 | 0.01 |" in stdout and "| change over 200 | 0.01 |" in stdout
    assert (tmp_path / "signals.png").exists() and (tmp_path / "returns.png").exists()


def test_the_study_lists_the_settings_that_stop_after_the_returns_plateau(tmp_path: Path) -> None:
    nan = float("nan")
    changes = [nan, 0.05, 0.03, 0.008, 0.004, 0.004]
    rows = [{"updates": 100 * i, "change": c, "q_bias": 0.0, "loss": 1.0, "seconds": 1.0} for i, c in enumerate(changes)]
    signals = {"env": "A-v0", "at": 50, "seed": 0, "check_freq": 100, "rows": rows, "seconds": 5.0}
    # the best N is 300 (21 +- 2): N = 200's 20 is within one std of it, N = 100's 10 is not: the plateau is 200
    returns = [(100, 10.0, 1.0), (200, 20.0, 2.0), (300, 21.0, 2.0), (500, 20.5, 1.0)]
    results = [{"n": n, "return": r, "std": std, "returns": [r - std, r + std]} for n, r, std in returns]
    (tmp_path / "signals__A-v0__0__50.json").write_text(json.dumps(signals))
    returns_file = {"env": "A-v0", "at": 50, "seed": 0, "online_steps": 10, "rows": results}
    (tmp_path / "returns__A-v0__0__50.json").write_text(json.dumps(returns_file))
    args = ["--out", str(tmp_path), "--n", "100", "200", "300", "500", "--patiences", "100"]
    stdout = _run("benchmarks/convergence_study.py", "report", *args, "--tolerances", "0.003", "0.01", "0.04", "0.06")
    chosen = stdout.split("at every checkpoint: A-v0 50 (plateau 200)")[1].splitlines()[4:]
    # 4%: under it from 100 updates on, stops at 200; 1% at 300; 0.3% never (all 500); 6% stops at 100, too early
    assert chosen[:3] == [
        "| change over 100 | 0.04 | 100 | 200 | 200 |",
        "| change over 100 | 0.01 | 100 | 300 | 300 |",
        "| change over 100 | 0.003 | 100 | 500 | 500 |",
    ], stdout
    assert "| 0.06 |" not in "\n".join(chosen), stdout
    # the control: the fixed N that reaches the plateau (200 updates here, fewer than any rule that qualifies)
    assert "| fixed N (no rule) | | | 200 | 200 |" in stdout, stdout


def test_render_agent_writes_a_labelled_gif_of_the_episode_it_scores(tmp_path: Path) -> None:
    import gymnasium as gym
    from PIL import Image

    from sb3_speq import SPEQ

    model = SPEQ("MlpPolicy", "Pendulum-v1", learning_starts=50, policy_kwargs={"net_arch": [8]}, seed=0)
    model.learn(100)
    model.save(tmp_path / "pendulum")
    out = tmp_path / "pendulum.gif"
    args = ["--env", "Pendulum-v1", "--out", str(out), "--max-steps", "40", "--every", "2", "--seed", "3"]
    stdout = _run("benchmarks/render_agent.py", str(tmp_path / "pendulum.zip"), *args)
    env, total = gym.make("Pendulum-v1"), 0.0
    obs, _ = env.reset(seed=3)
    for _ in range(40):  # the same deterministic episode, scored without rendering
        obs, reward, *_ = env.step(model.predict(obs, deterministic=True)[0])
        total += float(reward)
    assert f"return {total:,.0f} in 40 steps (episode seed 3); trained 100 env steps; 20 frames" in stdout, stdout
    gif = Image.open(out)
    assert gif.n_frames == 20 and out.stat().st_size < 2_000_000


def test_render_agent_films_through_the_env_s_tracking_camera_where_it_has_one() -> None:
    # Gymnasium's default view of Hopper-v5 stays where the episode starts, and the hopper leaves it
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from render_agent import render_env
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    hopper = render_env("Hopper-v5", "track", {})
    track = hopper.unwrapped.model.camera("track").id  # type: ignore[attr-defined]
    assert hopper.unwrapped.mujoco_renderer.camera_id == track  # type: ignore[attr-defined]
    plain = render_env("Hopper-v5", "no_such_camera", {})
    assert plain.unwrapped.mujoco_renderer.camera_id in (None, -1)  # type: ignore[attr-defined]
    pendulum = render_env("Pendulum-v1", "track", {})  # no MuJoCo model: its own view
    assert pendulum.render_mode == "rgb_array"
