"""RL Zoo end to end: the real ``rl_zoo3`` CLI in a subprocess, at tiny budgets on Pendulum-v1."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")
optuna = pytest.importorskip("optuna")

from sb3_speq import SPEQ  # noqa: E402
from sb3_speq.zoo import hyperparams_path  # noqa: E402

TINY = ["learning_starts:100", "stabilization_freq:200", "stabilization_steps:30", "policy_kwargs:dict(net_arch=[32])"]
ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


def zoo(*args: str, cwd: Path, module: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", module] if module else [str(Path(sys.executable).parent / "rl_zoo3")]
    result = subprocess.run([*command, *args], cwd=cwd, capture_output=True, text=True, timeout=600, env=ENV, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cwd = tmp_path_factory.mktemp("zoo")
    result = zoo("train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "400", "-f", "logs", "-params", *TINY, cwd=cwd)
    assert f"Loading hyperparameters from: {hyperparams_path()}" in result.stdout
    assert "SPEQ stabilization phase 2: 30 critic updates" in result.stdout
    return cwd


def test_the_shipped_yaml_is_found() -> None:
    assert hyperparams_path().is_file()


def test_train_saves_a_model_speq_loads(trained: Path) -> None:
    model = SPEQ.load(trained / "logs" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert model.n_stabilization_phases == 2
    assert model.stabilization_steps == 30


def test_conf_file_from_the_user_wins(tmp_path: Path) -> None:
    conf = tmp_path / "mine.yml"
    conf.write_text(
        "Pendulum-v1:\n  n_timesteps: 150\n  policy: MlpPolicy\n  learning_starts: 50\n"
        "  stabilization_freq: 100\n  stabilization_steps: 7\n"
    )
    result = zoo("train", "--algo", "speq", "--env", "Pendulum-v1", "-f", "logs", "--conf-file", str(conf), cwd=tmp_path)
    assert f"Loading hyperparameters from: {conf}" in result.stdout
    assert "SPEQ stabilization phase 1: 7 critic updates" in result.stdout


def test_enjoy_and_record_video(trained: Path) -> None:
    result = zoo("enjoy", "--algo", "speq", "--env", "Pendulum-v1", "-f", "logs", "--no-render", "-n", "250", cwd=trained)
    assert "Mean reward" in result.stdout
    zoo("--algo", "speq", "--env", "Pendulum-v1", "-f", "logs", "-n", "50", cwd=trained, module="rl_zoo3.record_video")
    assert list((trained / "logs").rglob("*.mp4"))


def test_plot_train(trained: Path) -> None:
    zoo("plot_train", "--algo", "speq", "--env", "Pendulum-v1", "-f", "logs", "-w", "1", cwd=trained)


def test_explicit_console_script(tmp_path: Path) -> None:
    script = str(Path(sys.executable).parent / "sb3-speq-zoo")
    result = subprocess.run(
        [script, "train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "250", "-f", "logs", "-params", *TINY],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env={**ENV, "SB3_SPEQ_NO_ZOO_HOOK": "1"},
        check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "logs" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip").exists()


def test_two_workers_fill_one_study(tmp_path: Path) -> None:
    storage = tmp_path / "study.log"
    args = ["train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "300", "-optimize", "--n-trials", "2"]
    args += ["--n-evaluations", "1", "--eval-episodes", "1", "--study-name", "shared", "--storage", str(storage)]
    args += ["-params", "learning_starts:100", "policy_kwargs:dict(net_arch=[32])", "-f", "logs"]
    command = [str(Path(sys.executable).parent / "rl_zoo3"), *args]
    workers = [
        subprocess.Popen(
            [*command, "--seed", str(seed)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV
        )
        for seed in (1, 2)
    ]
    for worker in workers:
        _, err = worker.communicate(timeout=600)
        assert worker.returncode == 0, err.decode()[-3000:]
    study = optuna.load_study(
        study_name="shared",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 4  # 2 trials from each worker, in one study
    for trial in complete:
        assert {"stabilization_freq", "stabilization_steps", "dropout_rate"} <= set(trial.params)


def test_optimize_keeps_a_pinned_f_and_scales_n_to_the_budget(tmp_path: Path) -> None:
    storage = tmp_path / "pinned.log"
    args = ["train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "600", "-optimize", "--n-trials", "2"]
    args += ["--n-evaluations", "1", "--eval-episodes", "1", "--study-name", "pinned", "--storage", str(storage)]
    args += ["-params", "learning_starts:100", "stabilization_freq:300", "policy_kwargs:dict(net_arch=[32])", "-f", "logs"]
    zoo(*args, cwd=tmp_path)
    study = optuna.load_study(
        study_name="pinned",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    trials = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(trials) == 2
    for trial in trials:
        assert "stabilization_freq" not in trial.params  # pinned at 300: phases at 300 and 600
        assert trial.params["stabilization_steps"] <= 900


def test_adaptive_phase_keys_from_the_command_line(tmp_path: Path) -> None:
    params = [*TINY, "early_stopping:dict(patience=10, check_freq=10, tolerance=0.05)"]
    result = zoo(
        "train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "400", "-f", "logs", "-params", *params, cwd=tmp_path
    )
    assert "critics' change:" in result.stdout  # the phases ran with the convergence rule
    model = SPEQ.load(tmp_path / "logs" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert model.early_stopping is not None
    assert (model.early_stopping.patience, model.early_stopping.check_freq) == (10, 10)


def test_continuing_from_a_checkpoint_at_a_multiple_of_f_keeps_every_phase(tmp_path: Path) -> None:
    # uninterrupted: 400 env steps, phases at 200 and 400
    zoo("train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "400", "-f", "full", "-params", *TINY, cwd=tmp_path)
    full = SPEQ.load(tmp_path / "full" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    # interrupted: a checkpoint at 200 (a multiple of F, saved before that step's phase), then -i for
    # the remaining 200 (RL Zoo counts them from 0: its phase at 200 is the uninterrupted run's 400)
    args = ["train", "--algo", "speq", "--env", "Pendulum-v1", "-f", "part", "-params", *TINY]
    zoo(*args, "-n", "250", "--save-freq", "200", "--save-replay-buffer", cwd=tmp_path)
    checkpoint = tmp_path / "part" / "speq" / "Pendulum-v1_1" / "rl_model_200_steps.zip"
    assert SPEQ.load(checkpoint).pending_stabilization_phases == 1
    zoo(*args, "-n", "200", "-i", str(checkpoint), cwd=tmp_path)
    resumed = SPEQ.load(tmp_path / "part" / "speq" / "Pendulum-v1_2" / "Pendulum-v1.zip")
    assert resumed.n_stabilization_phases == full.n_stabilization_phases == 2
    assert resumed.critic_updates_stabilization == full.critic_updates_stabilization == 60


def test_continuing_with_a_bad_override_fails_before_training(trained: Path) -> None:
    model = trained / "logs" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip"
    command = [str(Path(sys.executable).parent / "rl_zoo3"), "train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "100"]
    command += ["-f", "logs", "-i", str(model), "-params", *TINY, "early_stopping:dict(patience=10, check_freq=0)"]
    result = subprocess.run(command, cwd=trained, capture_output=True, text=True, timeout=120, env=ENV, check=False)
    assert result.returncode != 0  # it hung for ever before
    assert "early_stopping.check_freq must be an integer >= 1, got 0" in result.stderr


def test_speq_on_crossq_trains_and_plays_back_from_the_command_line(tmp_path: Path) -> None:
    from sb3_speq.crossq import SPEQCrossQ

    params = ["learning_starts:100", "stabilization_freq:200", "stabilization_steps:30"]
    params += ["policy_kwargs:dict(net_arch=dict(pi=[32], qf=[32]))"]
    zoo("train", "--algo", "speq_crossq", "--env", "Pendulum-v1", "-n", "400", "-f", "logs", "-params", *params, cwd=tmp_path)
    model = SPEQCrossQ.load(tmp_path / "logs" / "speq_crossq" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert (model.n_stabilization_phases, model.critic_updates_stabilization) == (2, 60)
    played = zoo(
        "enjoy", "--algo", "speq_crossq", "--env", "Pendulum-v1", "-f", "logs", "-n", "200", "--no-render", cwd=tmp_path
    )
    assert "Mean reward" in played.stdout
