"""The README's quick start runs as documented (at a tiny budget)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: examples/tune_speq.py with tiny settings (tests/test_distributed.py runs it too)
TUNE = [
    sys.executable,
    str(ROOT / "examples" / "tune_speq.py"),
    "--learning-starts",
    "100",
    "--freq-range",
    "100",
    "200",
    "--steps-range",
    "10",
    "30",
    "--eval-episodes",
    "1",
]


def test_quickstart_trains_and_evaluates(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "quickstart.py"),
            "--steps",
            "300",
            "--freq",
            "100",
            "--n-updates",
            "50",
            "--learning-starts",
            "100",
            "--eval-episodes",
            "1",
            "--save",
            str(tmp_path / "model"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "SPEQ stabilization phase 2: 50 critic updates" in result.stdout
    assert "Pendulum-v1: mean return" in result.stdout
    assert (tmp_path / "model.zip").exists()


def test_docs_build(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "site" / "speq" / "index.html").exists()


def _tune(*args: str, ok: bool = True) -> str:
    """Run examples/tune_speq.py with tiny settings (and ``args``); return its stdout (its stderr if not ``ok``)."""
    result = subprocess.run(
        [*TUNE, *args],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    if not ok:
        assert result.returncode != 0
        return result.stderr
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def test_tune_example_writes_a_pareto_front(tmp_path: Path) -> None:
    stdout = _tune("--steps", "300", "--trials", "2", "--plot", str(tmp_path / "front.png"), "--early-stopping", "both")
    assert "Pareto front, fixed N" in stdout and "Pareto front, early stopping" in stdout
    assert "patience=" in stdout
    assert (tmp_path / "front.png").stat().st_size > 0


def test_tune_example_resumes_a_study_to_its_total(tmp_path: Path) -> None:
    storage = tmp_path / "study.log"
    for trials in ("1", "2", "2"):  # the last run finds the study full and runs nothing
        _tune(
            "--steps",
            "200",
            "--trials",
            trials,
            "--storage",
            str(storage),
            "--study-name",
            "resume",
            "--plot",
            str(tmp_path / "front.png"),
        )
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    study = optuna.load_study(study_name="resume", storage=JournalStorage(JournalFileBackend(str(storage))))
    assert len(study.trials) == 2
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in study.trials)


def test_tune_example_without_a_study_name_resumes_the_same_study(tmp_path: Path) -> None:
    storage = tmp_path / "study.log"
    for _ in range(2):  # the same command twice: one study, not two
        stdout = _tune("--steps", "200", "--trials", "1", "--storage", str(storage), "--plot", str(tmp_path / "f.png"))
    assert "using 'speq-Pendulum-v1'" in stdout
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    summaries = optuna.get_all_study_summaries(JournalStorage(JournalFileBackend(str(storage))))
    assert [(s.study_name, s.n_trials) for s in summaries] == [("speq-Pendulum-v1", 1)]


def test_tune_example_refuses_bad_budgets() -> None:
    assert "--trials must be >= 1, got -1" in _tune("--trials", "-1", ok=False)
    assert "must exceed --learning-starts (100)" in _tune("--steps", "50", ok=False)


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--eval-episodes", "0"], "--eval-episodes"),
        (["--freq-range", "300", "100"], "--freq-range"),
        (["--steps-range", "0", "10"], "--steps-range"),
        (["--heartbeat", "-1"], "--heartbeat"),
        (["--learning-starts", "-5"], "--learning-starts must be >= 0, got -5"),
    ],
)
def test_the_tuning_example_refuses_bad_flags(flags: list[str], named: str, tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "examples" / "tune_speq.py"), *flags, "--trials", "1", "--steps", "600"]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2 and named in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr and not (tmp_path / "pareto_front.png").exists()
