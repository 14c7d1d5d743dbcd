"""Optuna storage for tuning across machines: one study in a database, many workers, heartbeats (docs/zoo.md)."""

from __future__ import annotations

import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import optuna

#: seconds between two heartbeats of a running trial (a trial is stale after ``grace_period``)
HEARTBEAT_INTERVAL = 60
#: times a failed (stale) trial's parameters are tried again
MAX_RETRY = 3
#: seconds a database server has to answer a new connection (a URL's own ``connect_timeout`` wins)
CONNECT_TIMEOUT = 10
#: the module a SQLAlchemy driver imports -> (the package that installs it, this package's extra that has it)
DRIVERS = {
    "psycopg": ("'psycopg[binary]'", "distributed"),
    "psycopg2": ("psycopg2-binary", None),
    "MySQLdb": ("mysqlclient", None),
    "pymysql": ("PyMySQL", None),
}
#: the directions a study can have
DIRECTIONS = ("maximize", "minimize")


class StorageError(ValueError):
    """The storage URL does not parse, its server cannot be reached, or it refuses the credentials."""


def open_storage(
    url: str,
    heartbeat_interval: int | None = HEARTBEAT_INTERVAL,
    grace_period: int | None = None,
    max_retry: int | None = MAX_RETRY,
) -> optuna.storages.BaseStorage:
    """
    An Optuna storage for ``url``, its server reached first (:class:`StorageError` if not), its tables created
    safely by workers that start at once, with heartbeats (a stale trial fails and is tried again).

    :param url: a SQLAlchemy URL (``postgresql+psycopg://user:password@host:port/db``) or a journal ``.log`` path
    :param heartbeat_interval: seconds between heartbeats (``None``: no heartbeat)
    :param grace_period: seconds without a heartbeat before a trial is stale (default: twice the interval)
    :param max_retry: how many times the parameters of a failed trial are tried again
    """
    if url.endswith(".log"):
        from optuna.storages.journal import JournalFileBackend

        Path(url).parent.mkdir(parents=True, exist_ok=True)  # as RL Zoo does for its own journal files
        return optuna.storages.JournalStorage(JournalFileBackend(url))
    import sqlalchemy
    from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError

    try:
        parsed = sqlalchemy.engine.make_url(url)
    except (ArgumentError, ValueError) as error:
        raise StorageError(f"storage: {url!r} is not a database URL ({error})") from None
    shown = parsed.render_as_string(hide_password=True)
    if parsed.get_backend_name() in ("postgresql", "mysql") and "connect_timeout" not in parsed.query:
        parsed = parsed.update_query_dict({"connect_timeout": str(CONNECT_TIMEOUT)})  # never wait forever
    try:
        engine = sqlalchemy.create_engine(parsed)
    except (ArgumentError, NoSuchModuleError, ValueError) as error:
        raise StorageError(f"storage: {shown} is not a database URL ({error})") from None
    except ImportError as error:
        raise StorageError(f"storage {shown}: {_missing_driver(error)}") from None
    try:
        with engine.connect() as connection:
            if parsed.get_backend_name() == "sqlite":  # SQLite opens any file: the first read finds out
                connection.exec_driver_sql("PRAGMA schema_version")
    except DBAPIError as error:
        message = str(error.orig).strip().splitlines()[0] if error.orig is not None else str(error)
        raise StorageError(f"storage {shown}: {_unreachable(parsed, message)}: {message}") from None
    finally:
        engine.dispose()
    return _rdb_storage(parsed.render_as_string(hide_password=False), heartbeat_interval, grace_period, max_retry)


def _unreachable(url: Any, message: str) -> str:
    """Why the server of ``url`` (a SQLAlchemy URL) did not take a connection, from its driver's ``message``."""
    if url.get_backend_name() == "sqlite":
        if "not a database" in message:
            return f"the file {url.database} is not a SQLite database"
        return f"the database file {url.database} cannot be opened"
    if "password" in message or "authentication" in message:
        return f"the server refused the credentials of user {url.username!r}"
    if "resolve" in message:
        return f"the host {url.host!r} cannot be resolved"
    if "timeout" in message.lower():
        return f"the server did not answer within the connect timeout ({url.query['connect_timeout']} s)"
    return "the server cannot be reached (is it running, and is the port open?)"


def _rdb_storage(
    url: str, heartbeat_interval: int | None, grace_period: int | None, max_retry: int | None
) -> optuna.storages.RDBStorage:
    """Optuna's storage on a server that answers; its tables created safely by workers that start at once."""
    from sqlalchemy.exc import IntegrityError, ProgrammingError

    kwargs: dict[str, Any] = {"heartbeat_interval": heartbeat_interval, "grace_period": grace_period}
    if heartbeat_interval and hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback"):  # Optuna >= 4.9
        kwargs["heartbeat_stale_trial_callback"] = optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=max_retry)
    elif heartbeat_interval:
        kwargs["failed_trial_callback"] = optuna.storages.RetryFailedTrialCallback(max_retry=max_retry)
    for _ in range(4):
        try:
            return optuna.storages.RDBStorage(url, **kwargs)
        except (IntegrityError, ProgrammingError):  # another worker is creating the same tables right now
            time.sleep(0.2 + random.random())
    return optuna.storages.RDBStorage(url, **kwargs)  # the fifth try raises what it meets


def _missing_driver(error: ImportError) -> str:
    """What to install for the database driver that ``error`` did not find."""
    module = (error.name or "").split(".")[0]
    if module not in DRIVERS:
        return f"the database driver is not installed ({error})"
    package, extra = DRIVERS[module]
    hint = f"pip install {package}"
    if extra is not None:
        hint += f" (or pip install 'sb3-speq[{extra}]')"
    elif module == "psycopg2":
        hint += " (or use postgresql+psycopg:// with pip install 'sb3-speq[distributed]')"
    return f"its driver {module!r} is not installed: {hint}"


def open_study(
    storage: optuna.storages.BaseStorage | str, study_name: str, directions: str | Sequence[str], **kwargs: Any
) -> optuna.Study:
    """
    Create or load the study ``study_name`` in ``storage`` (from :func:`open_storage`, or a URL); refuse one
    that exists with other ``directions`` (left unchanged). ``kwargs`` go to ``optuna.create_study``.

    :param directions: ``"maximize"`` / ``"minimize"``, or a list of them (one per objective)
    """
    if not isinstance(study_name, str) or not study_name:
        raise ValueError(f"study_name must be a non-empty string, got {study_name!r}")
    directions = [directions] if isinstance(directions, str) else list(directions)
    if not directions:
        raise ValueError("directions: give at least one ('maximize' or 'minimize')")
    for direction in directions:
        if not isinstance(direction, str) or direction.lower() not in DIRECTIONS:
            raise ValueError(f"directions: {direction!r} is not 'maximize' or 'minimize'")
    if isinstance(storage, str):
        storage = open_storage(storage)
    wanted = [optuna.study.StudyDirection[d.upper()] for d in directions]
    try:
        existing = optuna.load_study(study_name=study_name, storage=storage)
    except KeyError:
        existing = None
    if existing is not None and list(existing.directions) != wanted:
        have = [d.name.lower() for d in existing.directions]
        raise StorageError(
            f"study {study_name!r} exists with directions {have}, not {list(directions)}: choose another study name"
        )
    return optuna.study.create_study(  # not optuna.create_study, which RL Zoo's wrapper replaces
        storage=storage, study_name=study_name, directions=wanted, load_if_exists=True, **kwargs
    )
