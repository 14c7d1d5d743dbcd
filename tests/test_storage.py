"""
The storages of tuning across machines (:mod:`sb3_speq.zoo.storage`) without a database server: one that
hangs, a missing driver, a file that cannot be opened or is not SQLite, a host that does not resolve, and
``open_study``'s arguments.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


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


def test_a_file_that_is_not_a_sqlite_database_is_one_clear_line(tmp_path: Path) -> None:
    from sb3_speq.zoo.storage import StorageError, open_storage

    (tmp_path / "notadb.db").write_text("not a database\n")
    with pytest.raises(StorageError, match=r"^storage sqlite:///\S*notadb.db: the file \S*notadb.db is not a SQLite database"):
        open_storage(f"sqlite:///{tmp_path / 'notadb.db'}")
    assert (tmp_path / "notadb.db").read_text() == "not a database\n"  # left as it was
