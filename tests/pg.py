"""A throwaway PostgreSQL server for the tests, from Debian's ``postgresql`` package.

:func:`postgres_server` (session-scoped) runs ``initdb`` and ``pg_ctl`` in a
temporary folder and listens only on a Unix socket in that folder (no TCP
port, so parallel runs never collide). PostgreSQL refuses to run as root,
so under root (CI) the folder is given to the unprivileged user ``nobody``
and every server command runs through ``runuser``. Missing binaries fail
the tests: they are installed by ``scripts/setup.sh --test`` and must never
be skipped silently.

:func:`pg_url` (per test) is a fresh, empty database on that server.
``bench/history.py`` uses :func:`start_server` and :func:`stop_server` directly.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

SERVER_USER = "nobody"
START_TIMEOUT_S = 60


@dataclass(frozen=True)
class PostgresServer:
    """A running server: its socket folder and superuser name."""

    socket_dir: Path
    user: str

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@/{database}?host={self.socket_dir}"

    def psql(self, sql: str, database: str = "postgres") -> str:
        """Run SQL with the package's ``psql`` (autocommit, as CREATE DATABASE needs)."""
        result = subprocess.run([str(_bin("psql")), "-h", str(self.socket_dir), "-U", self.user, "-d", database,
                                 "-v", "ON_ERROR_STOP=1", "-At", "-c", sql],
                                capture_output=True, text=True, timeout=60, check=False)
        if result.returncode != 0:
            raise RuntimeError(f"psql {sql!r}: {result.stderr.strip()}")
        return result.stdout.strip()

    def new_database(self) -> str:
        name = f"t_{uuid.uuid4().hex[:12]}"
        self.psql(f"CREATE DATABASE {name}")
        return self.url(name)


def _bin(name: str) -> Path:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"),
                   key=lambda p: int(Path(p).parts[4]) if Path(p).parts[4].isdigit() else 0)
    if found:
        return Path(found[-1])
    on_path = shutil.which(name)
    if on_path:
        return Path(on_path)
    raise RuntimeError(f"PostgreSQL's {name} not found in /usr/lib/postgresql/*/bin: "
                       "install it with scripts/setup.sh --test (Debian package postgresql)")


def _as_server_user(args: list[str]) -> list[str]:
    if os.geteuid() != 0:
        return args
    return ["runuser", "-u", SERVER_USER, "--", *args]


def start_server() -> tuple[PostgresServer, Path]:
    """initdb + pg_ctl start in a new temp folder; returns the server and its data folder.

    Raises
    ------
    RuntimeError
        The binaries are missing or the server did not start (the message says why).
    """
    root = Path(tempfile.mkdtemp(prefix="station-pg-"))
    data = root / "data"
    if os.geteuid() == 0:
        entry = pwd.getpwnam(SERVER_USER)
        os.chown(root, entry.pw_uid, entry.pw_gid)
        user = SERVER_USER
    else:
        user = pwd.getpwuid(os.geteuid()).pw_name
    os.chmod(root, 0o755)
    log = root / "server.log"
    try:
        subprocess.run(_as_server_user([str(_bin("initdb")), "-D", str(data), "-U", user, "--auth=trust",
                                        "--no-sync", "-E", "UTF8"]),
                       check=True, capture_output=True, timeout=120)
        options = f"-c listen_addresses='' -k {root} -c fsync=off -c max_connections=60"
        subprocess.run(_as_server_user([str(_bin("pg_ctl")), "-D", str(data), "-l", str(log), "-o", options,
                                        "-w", "-t", str(START_TIMEOUT_S), "start"]),
                       check=True, capture_output=True, timeout=START_TIMEOUT_S + 30)
    except subprocess.CalledProcessError as exc:
        detail = (exc.stderr or b"").decode(errors="replace").strip()
        tail = log.read_text()[-1500:] if log.exists() else ""
        shutil.rmtree(root, ignore_errors=True)
        raise RuntimeError(f"could not start PostgreSQL: {detail} {tail}") from None
    return PostgresServer(root, user), data


def stop_server(server: PostgresServer, data: Path) -> None:
    """Stop the server at once and remove its folder."""
    subprocess.run(_as_server_user([str(_bin("pg_ctl")), "-D", str(data), "-m", "immediate", "-w", "stop"]),
                   capture_output=True, timeout=60, check=False)
    shutil.rmtree(server.socket_dir, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """A server for the whole session; a missing or broken PostgreSQL fails the tests, never skips."""
    try:
        server, data = start_server()
    except RuntimeError as exc:
        pytest.fail(str(exc))
    try:
        yield server
    finally:
        stop_server(server, data)


@pytest.fixture
def pg_url(postgres_server: PostgresServer) -> str:
    """A fresh empty database's SQLAlchemy URL."""
    return postgres_server.new_database()
