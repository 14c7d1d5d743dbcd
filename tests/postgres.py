"""A throwaway PostgreSQL server for the tests: its own data directory, a loopback port, a password."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

USER, PASSWORD = "optuna", "speq-test-password"


def bindir() -> Path | None:
    """Where ``initdb`` and ``pg_ctl`` are (``pg_config --bindir``, then the PATH), ``None`` without them."""
    try:
        folder = Path(subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, check=True).stdout.strip())
        if (folder / "initdb").exists():
            return folder
    except (OSError, subprocess.CalledProcessError):
        pass
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _as_server_user(command: list[str]) -> list[str]:
    # the server refuses to run as root: run it as the postgres user then
    return ["runuser", "-u", "postgres", "--", *command] if os.geteuid() == 0 else command


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def postgres_server() -> Iterator[dict[str, str | int]]:
    """Start a server, yield ``host``, ``port``, ``user``, ``password``, ``database`` and ``url``; stop it after."""
    folder = bindir()
    assert folder is not None
    root = Path(tempfile.mkdtemp(prefix="sb3-speq-pg-"))
    data, port = root / "data", free_port()
    (root / "pw").write_text(PASSWORD + "\n")
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
        shutil.chown(root / "pw", "postgres")

    def run(*cmd: str) -> None:
        subprocess.run(_as_server_user([str(folder / cmd[0]), *cmd[1:]]), check=True, capture_output=True)

    try:
        run("initdb", "-D", str(data), "-U", USER, "--pwfile", str(root / "pw"), "--auth=scram-sha-256")
        options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c max_connections=100 -c fsync=off"
        run("pg_ctl", "-D", str(data), "-o", options, "-l", str(root / "log"), "-w", "-t", "60", "start")
        url = f"postgresql+psycopg://{USER}:{PASSWORD}@127.0.0.1:{port}/postgres"
        server = {"host": "127.0.0.1", "port": port, "user": USER, "password": PASSWORD, "url": url, "root": str(root)}
        yield server
    finally:
        subprocess.run(
            _as_server_user([str(folder / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"]),
            capture_output=True,
            check=False,
        )
        time.sleep(0.2)
        shutil.rmtree(root, ignore_errors=True)


def create_database(server: dict, name: str) -> str:
    """A fresh database on ``server``; returns its URL."""
    import psycopg

    with psycopg.connect(
        host=server["host"],
        port=server["port"],
        user=server["user"],
        password=server["password"],
        dbname="postgres",
        autocommit=True,
    ) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql+psycopg://{server['user']}:{server['password']}@{server['host']}:{server['port']}/{name}"
