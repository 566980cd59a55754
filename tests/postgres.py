"""A PostgreSQL server for tests (issue 32 item 6): the stack docs/deploy.md runs MLflow on.

It runs from the Debian package's binaries (``apt-get install postgresql``; found on ``PATH``
or under ``/usr/lib/postgresql/*/bin``) in a fresh data folder, listening on a free loopback
port only, with trust authentication for one user (``mlflow``) and one database (``mlflow``),
and is stopped (``pg_ctl stop -m immediate``) at the end of the session. PostgreSQL refuses to
run as root: as root it runs as the package's ``postgres`` user. Without the binaries, the
driver (``psycopg``, the dev extra: SQLAlchemy 2.1 reads ``postgresql://`` with
psycopg 3) or such a user, :func:`postgres_missing` says why and the
tests that need it skip.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import pwd
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.mlflow_server import free_port

USER = DATABASE = "mlflow"

#: Tests on the session's ``postgres_mlflow_server`` run on one xdist worker, so the database
#: and its server start once (see ``tests.mlflow_server.on_the_server``).
on_postgres = pytest.mark.xdist_group("postgres")


def _binaries() -> Path | None:
    found = shutil.which("pg_ctl")
    if found:
        return Path(os.path.realpath(found)).parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    return Path(versions[-1]).parent if versions else None


def _run_as() -> list[str]:
    """The command prefix that runs a PostgreSQL binary as a user it accepts."""
    if os.geteuid() != 0:
        return []
    return ["runuser", "-u", "postgres", "--"]


def postgres_missing() -> str | None:
    """Why no PostgreSQL server can start here, or None."""
    if _binaries() is None:
        return "no PostgreSQL binaries (apt-get install postgresql)"
    if importlib.util.find_spec("psycopg") is None:
        return "no psycopg (pip install -e '.[dev]')"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root without a 'postgres' user to run the server as"
    return None


@dataclass
class PostgresServer:
    data: Path
    port: int

    @property
    def uri(self) -> str:
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{DATABASE}"

    def stop(self) -> None:
        pg_ctl = str(_binaries() / "pg_ctl")
        stop = [*_run_as(), pg_ctl, "stop", "-D", str(self.data), "-m", "immediate"]
        subprocess.run(stop, capture_output=True, timeout=60)
        shutil.rmtree(self.data.parent, ignore_errors=True)


def start_postgres() -> PostgresServer:
    """initdb in a new folder of its own under /tmp (pytest's are private to their owner, and
    the server may run as another user), start on 127.0.0.1:<free port> with its socket there,
    create the database."""
    bin_dir, prefix = _binaries(), _run_as()
    root = Path(tempfile.mkdtemp(prefix="d2t2-postgres-"))
    data, sockets = root / "pgdata", root / "sockets"
    sockets.mkdir()
    if prefix:  # the server's user must own its folders
        user = pwd.getpwnam("postgres")
        for path in (root, sockets):
            os.chown(path, user.pw_uid, user.pw_gid)

    def run(*command: str) -> None:
        done = subprocess.run([*prefix, *command], capture_output=True, text=True, timeout=120)
        if done.returncode:
            raise RuntimeError(f"{' '.join(command)} failed: {done.stdout}{done.stderr}")

    run(str(bin_dir / "initdb"), "-D", str(data), "-U", USER, "-A", "trust", "-E", "UTF8")
    port = free_port()
    options = f"-p {port} -k {sockets} -c listen_addresses=127.0.0.1 -c fsync=off"
    log = root / "postgres.log"
    run(str(bin_dir / "pg_ctl"), "start", "-w", "-D", str(data), "-l", str(log), "-o", options)
    server = PostgresServer(data, port)
    run(str(bin_dir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", USER, DATABASE)
    return server
