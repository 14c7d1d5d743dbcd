"""
The edges a user reaches: a subclass's ``load``, storages that hang or lack a driver, the smaller storage
errors, the tuning example's flags, the harness's refusals and early stopping's field names.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sb3_speq import SPEQ
from sb3_speq.speq.early_stopping import EarlyStopping

ROOT = Path(__file__).resolve().parents[1]
TINY = {"learning_starts": 50, "stabilization_freq": 100, "stabilization_steps": 10, "policy_kwargs": {"net_arch": [8]}}


class MySPEQ(SPEQ):
    """The ordinary way to add one argument to a subclass."""

    def __init__(self, *args: Any, my_flag: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.my_flag = my_flag


def test_a_subclass_with_kwargs_loads_with_overrides(tmp_path: Path) -> None:
    MySPEQ("MlpPolicy", "Pendulum-v1", my_flag=True, **TINY).save(tmp_path / "model")
    model = MySPEQ.load(tmp_path / "model", verbose=0, stabilization_freq=200)
    assert model.verbose == 0 and model.stabilization_freq == 200 and model.my_flag is True
    assert SPEQ.load(tmp_path / "model", verbose=0).verbose == 0
    # still refused: a name that no __init__ of the class takes
    with pytest.raises(ValueError, match=r"\['no_such_argument'\] are not MySPEQ arguments"):
        MySPEQ.load(tmp_path / "model", no_such_argument=1)
    with pytest.raises(ValueError, match=r"stabilization_freq must be"):
        MySPEQ.load(tmp_path / "model", stabilization_freq=-5)


def test_early_stopping_names_a_field_that_is_not_a_string() -> None:
    with pytest.raises(ValueError, match=r"unknown field\(s\) \[1, 'typo'\]"):
        EarlyStopping.parse({1: 2, "typo": 3, "patience": 3})


@pytest.fixture
def silent_server() -> Iterator[int]:
    """A TCP port that accepts connections (the kernel's handshake) and never answers."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(16)
        yield listener.getsockname()[1]


@pytest.mark.timeout(120)
def test_a_storage_that_never_answers_times_out(silent_server: int) -> None:
    pytest.importorskip("psycopg")
    from sb3_speq.zoo.storage import StorageError, open_storage

    url = f"postgresql+psycopg://optuna:secret@127.0.0.1:{silent_server}/db"
    start = time.monotonic()
    with pytest.raises(StorageError, match=r"did not answer within the connect timeout \(10 s\)") as error:
        open_storage(url)  # the default timeout
    assert 9 < time.monotonic() - start < 30
    assert "127.0.0.1" in str(error.value) and "secret" not in str(error.value) and "***" in str(error.value)
    start = time.monotonic()
    with pytest.raises(StorageError, match=r"connect timeout \(2 s\)"):
        open_storage(url + "?connect_timeout=2")  # the URL's own timeout wins
    assert time.monotonic() - start < 9


@pytest.mark.parametrize(
    "url, module, package",
    [
        ("postgresql+psycopg2://u:secret@127.0.0.1/db", "psycopg2", "psycopg2-binary"),
        ("mysql://u:secret@127.0.0.1/db", "MySQLdb", "mysqlclient"),
        ("mysql+pymysql://u:secret@127.0.0.1/db", "pymysql", "PyMySQL"),
    ],
)
def test_a_missing_driver_says_what_to_install(url: str, module: str, package: str) -> None:
    from sb3_speq.zoo.storage import StorageError, open_storage

    try:
        __import__(module)
        pytest.skip(f"{module} is installed here")
    except ImportError:
        pass
    with pytest.raises(StorageError, match=rf"pip install {package}") as error:
        open_storage(url)
    assert "secret" not in str(error.value)
    if package == "psycopg2-binary":  # the driver of the package's own extra, named as the alternative
        assert "postgresql+psycopg://" in str(error.value) and "sb3-speq[distributed]" in str(error.value)


def test_a_sqlite_file_that_cannot_be_opened_is_named(tmp_path: Path) -> None:
    from sb3_speq.zoo.storage import StorageError, open_storage

    path = tmp_path / "no_such_folder" / "study.db"
    with pytest.raises(StorageError, match=rf"the database file {path} cannot be opened: unable to open database file"):
        open_storage(f"sqlite:///{path}")


def test_open_study_takes_one_direction_as_a_string_and_refuses_a_bad_one(tmp_path: Path) -> None:
    from sb3_speq.zoo.storage import open_storage, open_study

    storage = open_storage(f"sqlite:///{tmp_path / 'study.db'}")
    study = open_study(storage, "s", "maximize")
    assert [d.name for d in study.directions] == ["MAXIMIZE"]
    with pytest.raises(ValueError, match=r"directions: 'up' is not 'maximize' or 'minimize'"):
        open_study(storage, "t", ["up"])


def test_rl_zoo_refuses_a_journal_study_with_other_directions(tmp_path: Path) -> None:
    optuna = pytest.importorskip("optuna")
    pytest.importorskip("rl_zoo3")
    from sb3_speq.zoo.storage import open_storage, open_study

    journal = str(tmp_path / "study.log")
    open_study(open_storage(journal), "existing", ["maximize", "minimize"])
    zoo = [str(Path(sys.executable).parent / "rl_zoo3"), "train", "--algo", "speq", "--env", "Pendulum-v1", "-n", "300"]
    zoo += ["-optimize", "--n-trials", "1", "--storage", journal, "--study-name", "existing", "-f", "logs"]
    zoo += ["-params", "learning_starts:100", "policy_kwargs:dict(net_arch=[8])"]
    result = subprocess.run(zoo, cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode != 0 and "exists with directions" in result.stdout + result.stderr, result.stderr[-2000:]
    study = optuna.load_study(study_name="existing", storage=open_storage(journal))
    assert study.trials == []  # refused before any trial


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


HARNESS = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "run", "--envs", "Pendulum-v1", "--seeds", "0"]
HARNESS += ["--steps", "100", "--scale", "0.02", "--eval-episodes", "1", "--threads", "1", "--systems", "sac"]


def harness(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*HARNESS, *args], capture_output=True, text=True, timeout=600, check=False)


def test_the_harness_names_what_changed_and_compares_values(tmp_path: Path) -> None:
    out = ["--out", str(tmp_path)]
    done = harness("--env-set", "max_episode_steps=50", "--tag", "t", *out)
    assert done.returncode == 0, done.stderr[-2000:]
    # every evaluation on a Monitor-wrapped env: SB3's warning is not printed
    assert "not wrapped with a ``Monitor``" not in done.stderr
    again = harness("--tag", "t", *out)
    assert again.returncode != 0 and "env_kwargs" in again.stderr and "{}" not in again.stderr, again.stderr[-2000:]

    pk = ["--systems", "sac", "--tag", "p", *out]
    first = harness("--set", "policy_kwargs=dict(net_arch=[8], log_std_init=-3)", *pk)
    assert first.returncode == 0, first.stderr[-2000:]
    recorded = json.loads((tmp_path / "runs" / "sac+p__Pendulum-v1__0.json").read_text())
    assert "use_sde" not in recorded["overrides"]  # what the user passed, not what SB3 added to it
    # the same values with the keys in another order: the same run, skipped as done
    same = harness("--set", "policy_kwargs=dict(log_std_init=-3, net_arch=[8])", *pk)
    assert same.returncode == 0 and "(done)" in same.stdout, same.stderr[-2000:]


# What the probes beyond the list found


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
    result = harness(*flags, "--out", str(tmp_path))
    assert result.returncode != 0 and message in result.stderr and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "runs").exists()


def test_the_report_refuses_a_missing_minutes_file(tmp_path: Path) -> None:
    command = [sys.executable, str(ROOT / "benchmarks" / "reproduce.py"), "report", "--out", str(tmp_path)]
    result = subprocess.run([*command, "--minutes", "nope.json"], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2 and "--minutes: no file nope.json" in result.stderr


def test_open_study_refuses_an_empty_name_or_no_direction(tmp_path: Path) -> None:
    from sb3_speq.zoo.storage import open_storage, open_study

    storage = open_storage(f"sqlite:///{tmp_path / 'study.db'}")
    with pytest.raises(ValueError, match=r"study_name must be a non-empty string, got ''"):
        open_study(storage, "", "maximize")
    with pytest.raises(ValueError, match=r"directions: give at least one"):
        open_study(storage, "s", [])


def test_a_host_that_does_not_resolve_is_named() -> None:
    pytest.importorskip("psycopg")
    from sb3_speq.zoo.storage import StorageError, open_storage

    with pytest.raises(StorageError, match=r"the host 'nonexistent\.invalid' cannot be resolved"):
        open_storage("postgresql+psycopg://u:pw@nonexistent.invalid/db")
