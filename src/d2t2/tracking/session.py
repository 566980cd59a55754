"""Where runs go, who made them, and the one way every tracking call talks to MLflow.

:func:`session` gives the :class:`Session` of the current tracking URI
(``$MLFLOW_TRACKING_URI``, default ``sqlite:///mlflow.db``). A session is built once per URI
per process: the URI is checked then (an ``http(s)://`` server's ``/health``, a refused file
store), MLflow's HTTP retries are bounded, the client is made (a new sqlite store migrated under
a lock), and each experiment it resolves is looked up once - and swept for orphaned runs.
Every call goes through :meth:`Session.call`, which turns MLflow and HTTP failures into one
:class:`~d2t2.errors.TrackingError` line naming the URI.

Runs d2t2 starts carry the host and process that started them (:func:`process_tags`); a run
still RUNNING whose process is gone (same host, dead pid) or that is older than
:data:`ORPHAN_AFTER_S` is marked FAILED, with the reason in ``d2t2.error``, by the next process
that resolves its experiment.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from d2t2 import __version__
from d2t2.errors import D2T2Error, TrackingError
from d2t2.home import file_lock

# mlflow (and requests) are imported inside the functions: importing d2t2.tracking stays cheap.

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
TRAINING_EXPERIMENT = "d2t2"
EVALUATION_EXPERIMENT = "d2t2-evaluation"
FIT_EXPERIMENT = "d2t2-fit"
HEALTH_TIMEOUT_S = 3.0

#: MLflow's HTTP retry settings, set unless the user set them. MLflow's own defaults (7 retries,
#: 120 s timeout) keep a client whose server went away retrying for ~8 minutes; these give up
#: within about a minute: 4 attempts of at most 10 s each, 0 + 4 + 8 s of backoff, 1 s jitter.
HTTP_RETRY_DEFAULTS = {
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "3",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER": "1.0",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "10",
}
#: A RUNNING run whose process cannot be checked (another host) is taken for an orphan once
#: this old: no d2t2 stage, pipeline or sweep is expected to run a day.
ORPHAN_AFTER_S = 24 * 3600.0

# Tags d2t2 writes and reads back (runs, registered models and versions).
KIND = "d2t2.kind"  # stage | pipeline | fit | evaluation | sweep | trial
STAGE = "d2t2.stage"
STAGE_KEY = "d2t2.stage_key"
EXPERIMENT = "d2t2.experiment"
MANAGED = "d2t2.managed"  # on registered models d2t2 created: what the worker looks at
MODEL = "d2t2.model"
VERSION = "d2t2.version_of"  # an evaluation run's model version (d2t2.version = code version)
EVAL_HASH = "d2t2.eval_hash"
ERROR = "d2t2.error"
EVALUATION_CONFIG = "d2t2.evaluation_config"
BUNDLE = "d2t2.bundle"  # the bundle folder a pipeline run exported (and a version holds)
HOST = "d2t2.host"
PID = "d2t2.pid"
PID_NAMESPACE = "d2t2.pid_namespace"
PARENT = "mlflow.parentRunId"


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


# --- the session ---------------------------------------------------------------------------


class Session:
    """One tracking URI, checked; its client; the experiments resolved so far."""

    def __init__(self, uri: str) -> None:
        self.uri = check_reachable(uri)
        #: Set once a call failed because the server stopped answering: best-effort calls
        #: (closing a failed stage run) are then skipped instead of retried for another minute.
        self.down = False
        self._experiments: dict[str, str] = {}
        if urlparse(uri).scheme in ("http", "https"):
            for name, value in HTTP_RETRY_DEFAULTS.items():
                os.environ.setdefault(name, value)

    @functools.cached_property
    def client(self):
        return _make_client(self.uri)

    @contextlib.contextmanager
    def call(self, what: str) -> Iterator[Any]:
        """The client, inside a block whose MLflow and HTTP failures become one line saying
        ``what`` failed at this URI."""
        from mlflow.exceptions import MlflowException
        from requests.exceptions import RequestException

        try:
            yield self.client
        except D2T2Error:
            raise
        except (MlflowException, RequestException, OSError) as err:
            raise self.failure(what, err) from None

    def failure(self, what: str, err: BaseException) -> TrackingError:
        """The one line that says ``what`` failed here, and why."""
        unreachable = connection_failure(err)
        if unreachable is not None:
            self.down = True
            return TrackingError(
                f"MLflow tracking server {self.uri} stopped answering while {what} "
                f"({unreachable}; gave up after {_retry_summary()}); rerun once it is back "
                "(finished stages are cached)"
            )
        database = database_failure(err)
        if database is not None:
            return TrackingError(f"{what} failed at {self.uri}: {database}")
        message = str(getattr(err, "message", err)).strip().splitlines()
        return TrackingError(
            f"{what} failed at {self.uri}: {message[0] if message else type(err).__name__}"
        )

    def experiment_id(self, name: str) -> str:
        """The id of experiment ``name`` (created, or restored if deleted); the first time this
        process asks, its orphaned runs are marked FAILED."""
        if name in self._experiments:
            return self._experiments[name]
        with self.call(f"opening experiment {name}") as client:
            experiment_id = _experiment_id(client, self.uri, name)
            mark_orphans(client, experiment_id)
        self._experiments[name] = experiment_id
        return experiment_id

    def known_experiment_id(self, name: str) -> str | None:
        """The id of experiment ``name`` if it exists (never creates it)."""
        if name in self._experiments:
            return self._experiments[name]
        with self.call(f"opening experiment {name}") as client:
            found = client.get_experiment_by_name(name)
        if found is None or found.lifecycle_stage == "deleted":
            return None
        return self.experiment_id(name)


_SESSIONS: dict[str, Session] = {}


def session() -> Session:
    """The session of the current tracking URI (built and checked on first use)."""
    uri = tracking_uri()
    found = _SESSIONS.get(uri)
    if found is None:
        found = _SESSIONS[uri] = Session(uri)
    import mlflow

    # The fluent API (log_model, artifact downloads) reads MLflow's global URIs, and a process
    # may switch between stores (a sweep driver, the tests): point them here on every use.
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    return found


def check_reachable(uri: str | None = None, timeout: float = HEALTH_TIMEOUT_S) -> str:
    """The tracking URI, once it is known to work; a :class:`TrackingError` line otherwise.
    Without ``uri``: the current one, checked once per process (see :func:`session`)."""
    if uri is None:
        return session().uri
    scheme = urlparse(uri).scheme
    if scheme in ("http", "https"):
        url = uri.rstrip("/") + "/health"
        try:
            with urllib.request.urlopen(url, timeout=timeout) as response:
                status = response.status
        except urllib.error.HTTPError as err:
            status = err.code
        except (OSError, ValueError) as err:
            reason = getattr(err, "reason", err)
            raise TrackingError(
                f"MLflow tracking server {uri} is unreachable ({reason}); start it (see "
                "docs/tracking.md: `mlflow server --host 127.0.0.1 --port 5000 ...`) or unset "
                "MLFLOW_TRACKING_URI to log to the local sqlite:///mlflow.db"
            ) from None
        if status != 200:
            raise TrackingError(
                f"MLflow tracking server {uri} answered {status} on /health; is it an MLflow "
                "server? Fix MLFLOW_TRACKING_URI or unset it to use sqlite:///mlflow.db"
            )
    elif scheme in ("", "file") and os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() != "true":
        raise TrackingError(
            f"MLFLOW_TRACKING_URI={uri} is a file store, which MLflow 3 refuses; use "
            "sqlite:///path/to/mlflow.db or an http(s):// server"
        )
    return uri


def connection_failure(err: BaseException) -> str | None:
    """A short reason when ``err`` means the server did not answer (refused, timed out, or
    only transient errors until the retries ran out); None for an answer that refused us."""
    from requests.exceptions import ConnectionError, RetryError, Timeout

    seen = err
    for _ in range(8):
        if isinstance(seen, ConnectionError | Timeout | RetryError):
            text = str(seen)
            errno = re.search(r"\[Errno -?\d+\] [^'\")]+", text)
            if errno:
                return errno.group(0).strip()
            if isinstance(seen, Timeout) or "timed out" in text:
                return "timed out"
            if isinstance(seen, RetryError):
                return "only error responses"
            return type(seen).__name__
        seen = seen.__cause__ or seen.__context__
        if seen is None:
            return None
    return None


def _retry_summary() -> str:
    from mlflow.environment_variables import (
        MLFLOW_HTTP_REQUEST_MAX_RETRIES,
        MLFLOW_HTTP_REQUEST_TIMEOUT,
    )

    retries = MLFLOW_HTTP_REQUEST_MAX_RETRIES.get()
    timeout = MLFLOW_HTTP_REQUEST_TIMEOUT.get()
    return f"{retries} retries of up to {timeout} s; MLFLOW_HTTP_REQUEST_* set them"


def database_failure(err: BaseException) -> str | None:
    """What the store's database itself said, where an MLflow error wraps a database error
    (SQLAlchemy's first line is about its autoflush, not the cause); None for any other."""
    from sqlalchemy.exc import DBAPIError

    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, DBAPIError) and err.orig is not None:
            said = str(err.orig).strip().splitlines()[0]
            if "readonly database" in said or "read-only" in said:
                return (
                    f"{said}: make the database file and its folder writable, or point "
                    "MLFLOW_TRACKING_URI at a store this process may write"
                )
            return said
        err = err.__cause__ or err.__context__
    return None


#: sqlite stores this process has already opened (and so migrated) under the lock.
_OPENED_SQLITE: set[str] = set()


def _make_client(uri: str):
    from mlflow.tracking import MlflowClient

    # A new sqlite store announces its schema migration at INFO on every process start, and a
    # database error is logged with its traceback before it is raised - to us, who say it in
    # one line (TrackingSession.failure).
    logging.getLogger("alembic.runtime.migration").setLevel(logging.WARNING)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    if not uri.startswith("sqlite:///") or uri in _OPENED_SQLITE:
        return MlflowClient(tracking_uri=uri, registry_uri=uri)

    # Two processes opening a new sqlite store at once both run its schema migration and one
    # fails ("Online migration expected to match one row"): open it one at a time, once.
    with file_lock(sqlite_file(uri)):
        client = MlflowClient(tracking_uri=uri, registry_uri=uri)
        client.search_experiments(max_results=1)
        client.search_registered_models(max_results=1)
    _OPENED_SQLITE.add(uri)
    return client


def _artifact_location(uri: str, experiment: str) -> str | None:
    """A sqlite store keeps artifacts in ``mlartifacts/<experiment>`` beside the database (as
    ``mlflow server`` does by default); a server decides for itself (``None``)."""
    database = sqlite_file(uri)
    if database is None:
        return None
    return (database.parent / "mlartifacts" / experiment).resolve().as_uri()


def sqlite_file(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI, also in sqlite's URI-filename form
    (``sqlite:///file:/path/db?mode=ro&uri=true``); None for another store."""
    prefix = "sqlite:///"
    if not uri.startswith(prefix):
        return None
    return Path(uri[len(prefix) :].split("?")[0].removeprefix("file:"))


def _experiment_id(client, uri: str, name: str) -> str:
    from mlflow.exceptions import MlflowException

    found = client.get_experiment_by_name(name)
    if found is not None:
        if found.lifecycle_stage == "deleted":
            client.restore_experiment(found.experiment_id)
        return found.experiment_id
    try:
        return client.create_experiment(name, artifact_location=_artifact_location(uri, name))
    except MlflowException:
        found = client.get_experiment_by_name(name)  # created by a concurrent process in between
        if found is None:  # or not at all (a store this process may not write)
            raise
        return found.experiment_id


# --- who: the code and the process ---------------------------------------------------------


@functools.cache
def code_version() -> dict[str, str]:
    """Tags naming the code: d2t2's version and, from a git checkout, the commit."""
    tags = {"d2t2.version": __version__}
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return tags
    if out.returncode == 0 and out.stdout.strip():
        tags["d2t2.git_commit"] = tags["mlflow.source.git.commit"] = out.stdout.strip()
    return tags


@functools.cache
def pid_namespace() -> str:
    """This process's pid namespace (Linux), or "" where unknown: containers sharing a host
    name (``--network host``) see each other's pids as dead, so a pid is only judged inside
    its own namespace."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return ""


def process_tags() -> dict[str, str]:
    """The tags every run d2t2 starts carries: who to ask whether it is still at work."""
    return {HOST: socket.gethostname(), PID: str(os.getpid()), PID_NAMESPACE: pid_namespace()}


def process_gone(
    host: str, pid: str, namespace: str, started_s: float, max_age_s: float, *, mine_alive=True
) -> str | None:
    """Why the process ``host``/``pid`` (in pid ``namespace``) that started something at unix
    time ``started_s`` cannot still be at work on it, or None if it may be. Only a process on
    this host and namespace can be checked; anything older than ``max_age_s`` counts as gone.
    ``mine_alive=False``: this very process counts as gone (it is not doing that work now)."""
    age = time.time() - started_s
    if age > max_age_s:
        return f"started {age / 3600:.1f} h ago, past the {max_age_s / 3600:g} h limit"
    if host != socket.gethostname() or not pid.isdigit():
        return None
    if namespace and pid_namespace() and namespace != pid_namespace():
        return None
    if int(pid) == os.getpid():
        return None if mine_alive else f"it is this process ({host}:{pid}), which gave it up"
    if int(pid) == 0:
        return f"no process {host}:{pid}"
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return f"its process {host}:{pid} is gone"
    except PermissionError:  # someone else's live process
        return None
    return None


def mark_orphans(client, experiment_id: str, max_age_s: float = ORPHAN_AFTER_S) -> list[str]:
    """Mark FAILED the RUNNING d2t2 runs of an experiment whose process is gone (see
    :func:`process_gone`), each with its reason in ``d2t2.error``. Returns their ids."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"attributes.status = 'RUNNING' and tags.`{KIND}` != ''",
        max_results=1000,
    )
    from mlflow.exceptions import MlflowException

    me = f"{socket.gethostname()}:{os.getpid()}"
    marked = []
    for run in runs:
        tags = run.data.tags
        gone = process_gone(
            tags.get(HOST, ""),
            tags.get(PID, ""),
            tags.get(PID_NAMESPACE, ""),
            (run.info.start_time or 0) / 1000,
            max_age_s,
        )
        if gone is None:
            continue
        try:
            client.set_tag(run.info.run_id, ERROR, f"abandoned: {gone}; marked FAILED by {me}")
            client.set_terminated(run.info.run_id, "FAILED")
        except MlflowException as err:
            # Tidying up must not stop the command (a server with permissions may refuse to
            # let us end someone else's run), unless the server itself is gone.
            if connection_failure(err) is not None:
                raise
            continue
        marked.append(run.info.run_id)
    return marked


def start_run(
    client, experiment_id: str, run_name: str, tags: dict[str, str], start_time: int | None = None
):
    """A new run, tagged with the code and the process that started it."""
    all_tags = {**code_version(), **process_tags(), **tags}
    return client.create_run(experiment_id, start_time=start_time, tags=all_tags, run_name=run_name)
