"""MLflow helpers for tests: a migrated empty database to copy, a real ``mlflow server``, and
MLflow's scoring server for a registered model (``mlflow models serve``).

A new sqlite database costs MLflow seconds of schema migrations; tests copy one made once.
The server is a subprocess on 127.0.0.1 with a sqlite backend and served artifacts (the
setup docs/tracking.md describes), stopped at the end of the session.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

#: Tests that use the session's ``mlflow_server`` fixture carry this mark, so that pyproject's
#: ``--dist loadgroup`` runs them on one xdist worker and the server (~50 s to start on a busy
#: 2-core machine) starts once, not once per worker.
on_the_server = pytest.mark.xdist_group("mlflow-server")


def migrated_database(path: Path) -> Path:
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    path.parent.mkdir(parents=True, exist_ok=True)
    SqlAlchemyStore(f"sqlite:///{path}", (path.parent / "mlartifacts").as_uri())
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class MlflowServer:
    url: str
    process: subprocess.Popen
    log: Path

    def stop(self) -> None:
        if self.process.poll() is None:
            # The server runs its workers in its own process group: stop them together.
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                # A short grace: uvicorn otherwise waits for the clients' idle keep-alive
                # connections, and nothing here needs a clean shutdown.
                self.process.wait(timeout=2)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=15)


def start_server(
    root: Path,
    template_db: Path | None = None,
    timeout: float = 300,
    backend_uri: str | None = None,
) -> MlflowServer:
    """``mlflow server`` on a sqlite file under ``root`` (a copy of ``template_db``), or on
    ``backend_uri`` (e.g. tests/postgres.py's database), with served artifacts."""
    root.mkdir(parents=True, exist_ok=True)
    if backend_uri is None:
        database = root / "server.db"
        if template_db is not None:
            shutil.copyfile(template_db, database)
        backend_uri = f"sqlite:///{database}"
    port = free_port()
    arguments = [
        "server",
        "--backend-store-uri",
        backend_uri,
        "--serve-artifacts",
        "--artifacts-destination",
        str(root / "artifacts"),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    server = spawn_mlflow(root, arguments, env, port, root / "server.log")
    return wait_until_healthy(server, timeout)


def start_model_server(
    root: Path, model_uri: str, tracking_uri: str, timeout: float = 300
) -> MlflowServer:
    """``mlflow models serve -m MODEL_URI --env-manager local`` on 127.0.0.1 (the scoring
    server: ``/ping``, ``/invocations``), reading the registry at ``tracking_uri``."""
    root.mkdir(parents=True, exist_ok=True)
    port = free_port()
    arguments = ["models", "serve", "-m", model_uri, "--env-manager", "local"]
    arguments += ["--host", "127.0.0.1", "--port", str(port)]
    # MLflow downloads the version into a temporary folder: one under ``root``
    (root / "tmp").mkdir(exist_ok=True)
    env = {
        **os.environ,
        "MLFLOW_TRACKING_URI": tracking_uri,
        "TMPDIR": str(root / "tmp"),
        # one torch thread, as conftest gives the tests' own process: the policy's tensors are
        # tiny, and on a busy 2-core machine torch's default threads made each request 2-10x
        # slower (docs/deploy.md, "Serving a registered model over REST")
        "OMP_NUM_THREADS": "1",
    }
    server = spawn_mlflow(root, arguments, env, port, root / "serve.log")
    return wait_until_healthy(server, timeout, "/ping")


def spawn_mlflow(
    root: Path, arguments: list[str], env: dict[str, str], port: int, log: Path
) -> MlflowServer:
    """``mlflow ARGUMENTS`` in its own process group (so :meth:`MlflowServer.stop` ends its
    workers too), its output in ``log``."""
    mlflow_bin = Path(sys.executable).with_name("mlflow")
    command = [str(mlflow_bin) if mlflow_bin.exists() else "mlflow", *arguments]
    process = subprocess.Popen(
        command,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        cwd=root,
        env={**env, "MLFLOW_DISABLE_TELEMETRY": "true"},
        start_new_session=True,
    )
    return MlflowServer(f"http://127.0.0.1:{port}", process, log)


def wait_until_healthy(server: MlflowServer, timeout: float, path: str = "/health") -> MlflowServer:
    """``server`` once ``path`` answers 200; stopped, with the end of its log, if it exits or
    does not answer within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.process.poll() is not None:
            raise RuntimeError(f"mlflow exited early:\n{server.log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(server.url + path, timeout=2) as response:
                if response.status == 200:
                    return server
        except OSError:
            time.sleep(0.3)
    server.stop()
    raise RuntimeError(f"mlflow did not answer {path}:\n{server.log.read_text()[-3000:]}")


class CuttableProxy:
    """A TCP forwarder to a server on 127.0.0.1 that can be cut at any moment: to a client, the
    server went away (open connections drop, new ones are refused), while the real server keeps
    serving the other tests of the session."""

    def __init__(self, target_url: str) -> None:
        import threading
        from urllib.parse import urlparse

        self._target = ("127.0.0.1", urlparse(target_url).port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._listener.getsockname()[1]}"
        self._open: list[socket.socket] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        import threading

        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self._target)
            with self._lock:
                self._open += [client, upstream]
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(source, sink), daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        # shutdown() wakes the accept() blocked in the other thread; close() alone may not.
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        with self._lock:
            for s in self._open:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                s.close()
