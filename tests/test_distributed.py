"""
Tuning across machines: workers started at once on one study in a real PostgreSQL server, a worker
killed mid-trial, and the errors of a bad storage. The server is started by the tests
(``tests/postgres.py``) and stopped after them.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest

from tests.postgres import bindir, create_database, postgres_server
from tests.test_examples import TUNE

optuna = pytest.importorskip("optuna")
pytest.importorskip("psycopg", reason="the PostgreSQL driver: pip install -e '.[tests]' (or the 'distributed' extra)")
pytest.importorskip("rl_zoo3")
if bindir() is None:
    pytest.skip(
        "no PostgreSQL binaries (initdb, pg_ctl): install them, e.g. `apt-get install postgresql` on Debian, "
        "so that `pg_config --bindir` names their folder",
        allow_module_level=True,
    )

from sb3_speq import SPEQ  # noqa: E402
from sb3_speq.zoo.storage import StorageError, open_storage, open_study  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", "SB3_SPEQ_HEARTBEAT_INTERVAL": "1"}
ZOO = str(Path(sys.executable).parent / "rl_zoo3")
#: an RL Zoo tuning run of SPEQ on Pendulum, 300 env steps a trial
ZOO_OPTIMIZE = [ZOO, "train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "300", "-optimize"]
TINY = ["learning_starts:100", "policy_kwargs:dict(net_arch=[32])"]
COMPLETE, FAIL, RUNNING = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL, optuna.trial.TrialState.RUNNING)


@pytest.fixture(scope="module")
def server() -> Iterator[dict]:
    with postgres_server() as running:
        yield running


def start(command: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(command, cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(workers: list[subprocess.Popen], timeout: float = 600) -> list[str]:
    outputs = []
    for worker in workers:
        out, _ = worker.communicate(timeout=timeout)
        assert worker.returncode == 0, out[-3000:]
        outputs.append(out)
    return outputs


def finished_trials(output: str) -> list[int]:
    """The trial numbers a worker reports as finished (Optuna's log line)."""
    return [int(n) for n in re.findall(r"Trial (\d+) finished with value", output)]


def test_rl_zoo_workers_started_at_once_fill_one_study_then_retrain_its_best(server: dict, tmp_path: Path) -> None:
    url = create_database(server, "zoo")  # fresh: the workers race to create Optuna's tables
    command = [
        *ZOO_OPTIMIZE,
        "--n-trials",
        "2",
        "--n-evaluations",
        "1",
        "--eval-episodes",
        "1",
        "--storage",
        url,
        "--study-name",
        "zoo",
        "-f",
        "logs",
        "-params",
        *TINY,
    ]
    outputs = finish([start(command, tmp_path) for _ in range(3)])
    study = optuna.load_study(study_name="zoo", storage=url)
    numbers = sorted(t.number for t in study.trials)
    assert [t.state for t in study.trials] == [COMPLETE] * 6  # 2 trials from each of the 3 workers
    assert numbers == list(range(6)) and sorted(n for out in outputs for n in finished_trials(out)) == numbers
    best = study.best_trial
    # RL Zoo's --trial-id retrains it with its parameters (through the package's converter)
    retrain = [
        ZOO,
        "train",
        "--algo",
        "speq",
        "--env",
        "Pendulum-v1",
        "-n",
        "300",
        "--storage",
        url,
        "--study-name",
        "zoo",
        "--trial-id",
        str(best.number),
        "-f",
        "best",
        "-params",
        "learning_starts:100",
    ]
    (printed,) = finish([start(retrain, tmp_path)])
    # the trial's values are what it prints, not the YAML's
    assert f"('stabilization_freq', {best.params['stabilization_freq']})" in printed, printed[-3000:]
    assert f"('stabilization_steps', {best.params['stabilization_steps']})" in printed
    assert "Default hyperparameters for environment" not in printed
    model = SPEQ.load(tmp_path / "best" / "speq" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert (model.stabilization_freq, model.stabilization_steps) == (
        best.params["stabilization_freq"],
        best.params["stabilization_steps"],
    )
    assert model.policy_kwargs["dropout_rate"] == best.params["dropout_rate"]
    assert model.policy_kwargs["net_arch"] == [64, 64]  # the YAML's, kept beside the trial's dropout rate


def test_tune_example_workers_started_at_once_share_the_study(server: dict, tmp_path: Path) -> None:
    url = create_database(server, "tune")
    command = [*TUNE, "--steps", "300", "--trials", "4", "--storage", url, "--study-name", "tune", "--plot", "f.png"]
    outputs = finish([start(command, tmp_path) for _ in range(2)])
    study = optuna.load_study(study_name="tune", storage=url)
    numbers = sorted(t.number for t in study.trials)
    assert all(t.state == COMPLETE for t in study.trials) and len(study.trials) >= 4
    assert numbers == list(range(len(numbers))) and sorted(n for out in outputs for n in finished_trials(out)) == numbers
    assert study.best_trials  # the Pareto front reads back


# the same heartbeat code behind both entry points: the literal RL Zoo command in the default run
@pytest.mark.parametrize("entry", [pytest.param("tune_speq", marks=pytest.mark.slow), "rl_zoo3"])
def test_a_killed_worker_s_trial_fails_and_is_retried(server: dict, entry: str, tmp_path: Path) -> None:
    url = create_database(server, f"killed_{entry}")
    # trials of several seconds, heartbeats every second (SB3_SPEQ_HEARTBEAT_INTERVAL for rl_zoo3): stale after 2 s
    if entry == "tune_speq":
        command = [
            *TUNE,
            "--steps",
            "3000",
            "--trials",
            "2",
            "--storage",
            url,
            "--study-name",
            "killed",
            "--heartbeat",
            "1",
            "--plot",
            "f.png",
        ]
    else:
        command = [
            ZOO,
            "train",
            "--algo",
            "speq",
            "--env",
            "Pendulum-v1",
            "-n",
            "2000",
            "-optimize",
            "--n-trials",
            "1",
            "--n-evaluations",
            "1",
            "--eval-episodes",
            "1",
            "--storage",
            url,
            "--study-name",
            "killed",
            "-f",
            "logs",
            "-params",
            *TINY,
        ]
    victim = start(command, tmp_path)
    storage = open_storage(url, heartbeat_interval=None)
    deadline = time.monotonic() + 120
    running: list = []
    while not running and time.monotonic() < deadline:
        time.sleep(0.2)
        with contextlib.suppress(KeyError):  # the study is not created yet
            running = optuna.load_study(study_name="killed", storage=storage).get_trials(states=(RUNNING,))
    assert running, "the worker never started a trial"
    time.sleep(1.5)  # mid-trial, a heartbeat or two recorded
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed_at = datetime.now()
    time.sleep(2.5)  # past the grace period: the next worker to start a trial finds it stale
    (output,) = finish([start(command, tmp_path)])
    trials = optuna.load_study(study_name="killed", storage=storage).trials
    (dead,) = [t for t in trials if t.number == running[0].number]
    assert dead.state == FAIL
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == dead.number]
    assert len(retries) == 1 and retries[0].state == COMPLETE and retries[0].params == dead.params
    assert not [t for t in trials if t.state == RUNNING]
    assert dead.datetime_complete is not None and retries[0].datetime_start is not None
    failed_after = (dead.datetime_complete - killed_at).total_seconds()
    retried_after = (retries[0].datetime_start - killed_at).total_seconds()
    print(
        f"{entry}: killed trial {dead.number}: FAIL {failed_after:.1f} s after SIGKILL, "
        f"its retry started {retried_after:.1f} s after"
    )
    assert failed_after < 60 and retried_after < 60, output[-2000:]


@pytest.mark.parametrize("case", ["unparsable", "server down", "wrong password"])
def test_a_bad_storage_is_a_clear_error_and_creates_nothing(server: dict, case: str, tmp_path: Path) -> None:
    url = create_database(server, f"bad_{case.replace(' ', '_')}")
    bad = {
        "unparsable": ("postgresql+psycopg://optuna@127.0.0.1:notaport/x", r"is not a database URL"),
        "server down": (f"postgresql+psycopg://optuna:pw@127.0.0.1:{server['port'] + 1}/x", r"cannot be reached"),
        "wrong password": (url.replace(server["password"], "wrong"), r"refused the credentials of user 'optuna'"),
    }
    bad_url, message = bad[case]
    with pytest.raises(StorageError, match=message):
        open_storage(bad_url)
    # the same error from both entry points, before any trial
    result = subprocess.run(
        [*TUNE, "--storage", bad_url, "--study-name", "s"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode != 0 and re.search(message, result.stderr), result.stderr[-2000:]
    zoo = [
        *ZOO_OPTIMIZE,
        "--n-trials",
        "1",
        "--storage",
        bad_url,
        "--study-name",
        "s",
        "-f",
        "logs",
    ]
    result = subprocess.run(zoo, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode != 0 and re.search(message, result.stdout + result.stderr)
    assert optuna.get_all_study_summaries(open_storage(url)) == []  # nothing half-created


def test_a_study_with_other_directions_is_refused_and_left_as_it_was(server: dict, tmp_path: Path) -> None:
    url = create_database(server, "directions")
    study = open_study(url, "existing", ["maximize"])
    study.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=1.0))
    with pytest.raises(
        StorageError, match=r"study 'existing' exists with directions \['maximize'\], not \['maximize', 'minimize'\]"
    ):
        open_study(url, "existing", ["maximize", "minimize"])
    result = subprocess.run(
        [*TUNE, "--storage", url, "--study-name", "existing"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode != 0 and "exists with directions" in result.stderr
    again = optuna.load_study(study_name="existing", storage=url)
    assert [d.name for d in again.directions] == ["MAXIMIZE"] and len(again.trials) == 1
    assert [s.study_name for s in optuna.get_all_study_summaries(url)] == ["existing"]
