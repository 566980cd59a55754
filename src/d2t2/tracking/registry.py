"""The model registry: registering a bundle, versions and their tags, aliases, and fetching a
version's bundle folder without running or unpickling anything.

Downloads land in temporary folders that are removed when the process exits (``atexit``), as
are the temporary folders MLflow makes itself while downloading or registering; the folders of a
process that was killed are removed by the next d2t2 process on the machine that does either.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import shutil
import socket
import tempfile
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from d2t2.errors import ModelError, TrackingError
from d2t2.tracking.session import (
    BUNDLE,
    EVALUATION_CONFIG,
    EXPERIMENT,
    MANAGED,
    check_reachable,
    code_version,
    connection_failure,
    pid_namespace,
    process_gone,
    session,
)

log = logging.getLogger("d2t2")

# mlflow, yaml, d2t2.bundle (omegaconf) and d2t2.serving (torch) are imported inside the
# functions that use them: importing d2t2.tracking stays cheap.

MODEL_NAME_IN_RUN = "policy"
#: What MLflow stores as the model's code ("models from code"): never a pickled object.
PYFUNC_FILE = Path(__file__).resolve().parent.parent / "serving" / "pyfunc_model.py"


@dataclass(frozen=True)
class RegisteredVersion:
    name: str
    version: str
    run_id: str

    @property
    def uri(self) -> str:
        return f"models:/{self.name}/{self.version}"


@dataclass(frozen=True)
class VersionRef:
    name: str
    version: str

    def __str__(self) -> str:
        return f"{self.name} v{self.version}"

    @property
    def uri(self) -> str:
        return f"models:/{self.name}/{self.version}"


@dataclass
class VersionInfo:
    name: str
    version: str
    aliases: list[str]
    tags: dict[str, str]
    run_id: str | None
    model_id: str | None
    created: int


# --- registration --------------------------------------------------------------------------


def register_bundle(client, run_id: str, result: Any, manifest: dict, name: str):
    """Log the bundle of ``result`` as the pyfunc model of run ``run_id`` and register it as a
    new version of ``name`` (created, tagged as d2t2's, if new) with one registry call."""
    import mlflow

    from d2t2.bundle import BUNDLE_FORMAT, PICKLE_SUFFIXES
    from d2t2.serving import bundle_spaces

    with _quiet_mlflow(), mlflow_temp_folder():
        info = mlflow.pyfunc.log_model(
            name=MODEL_NAME_IN_RUN,
            # A file path, not an object: MLflow stores the code, it cloudpickles nothing.
            python_model=str(PYFUNC_FILE),
            artifacts={"bundle": str(result.bundle_path)},
            signature=_signature(bundle_spaces(manifest)),
            pip_requirements=[
                f"d2t2=={code_version()['d2t2.version']}",
                f"mlflow=={mlflow.__version__}",
            ],
            metadata={"d2t2_format": BUNDLE_FORMAT, "d2t2_method": manifest["method"]},
        )
    files = _logged_files(client, info.model_id)
    pickled = [f for f in files if Path(f).suffix.lower() in PICKLE_SUFFIXES]
    if pickled:
        raise ModelError(f"refusing to register {name}: the logged model holds pickles {pickled}")
    if not client.search_registered_models(f"name = '{name}'"):
        with contextlib.suppress(mlflow.exceptions.MlflowException):  # a concurrent creator
            client.create_registered_model(
                name, tags={MANAGED: "true"}, description="d2t2 policy (docs/tracking.md)"
            )
    _remove_orphan_versions(client, name, str(result.bundle_path))
    tags = {
        EXPERIMENT: result.experiment,
        BUNDLE: str(result.bundle_path),
        "d2t2.method": manifest["method"],
        "d2t2.env": manifest["env"]["id"],
        "d2t2.dataset.id": result.dataset_id,
        "d2t2.dataset.digest": result.dataset_digest,
        # The worker's default evaluation settings for this version, readable without a download.
        EVALUATION_CONFIG: json.dumps(manifest["config"]["evaluation"], sort_keys=True),
        **code_version(),
    }
    version = client.create_model_version(
        name,
        source=info.model_uri,
        run_id=run_id,
        tags=tags,
        model_id=info.model_id,
        description=PREDICT_HELP,
    )
    return RegisteredVersion(name, str(version.version), run_id)


def _remove_orphan_versions(client, name: str, bundle: str) -> list[str]:
    """Delete the versions of ``bundle`` whose run FAILED: a run killed between registering
    and finishing (marked FAILED by the next process, tracking.session.mark_orphans) left a
    version nobody completed. The caller holds the home's export lock, under which no other
    run registers this bundle. Returns the deleted versions."""
    removed = []
    for mv in client.search_model_versions(f"name = '{name}'"):
        if mv.tags.get(BUNDLE) != bundle or not mv.run_id:
            continue
        if client.get_run(mv.run_id).info.status == "FAILED":
            client.delete_model_version(name, mv.version)
            log.warning(
                "d2t2: removed version %s of %s: its run %s failed", mv.version, name, mv.run_id
            )
            removed.append(str(mv.version))
    return removed


PREDICT_HELP = (
    "mlflow.pyfunc.load_model(uri).predict(histories) -> one action per history. A history is "
    "one row (DataFrame, list of dicts, or one dict): observations (t+1, obs_dim), actions so far "
    "(t[, act_dim]), rewards so far (t,). See docs/tracking.md."
)


def _signature(spaces):
    """The output's schema only. With an input schema MLflow checks and converts every predict
    input before d2t2 sees it, and gets histories wrong: it drops keys it does not know (a
    ``timesteps`` is ignored, not refused), fills a batch's t = 0 history that leaves out
    ``actions`` with a NaN it then refuses, and answers a refused input with the input's whole
    repr over many lines. :func:`d2t2.serving.parse_histories` checks the input instead, each
    problem one line (docs/tracking.md, "Predicting with it")."""
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    if spaces.discrete_actions:
        output = TensorSpec(np.dtype(np.int64), (-1,))
    else:
        output = TensorSpec(np.dtype(np.float32), (-1, spaces.action_dim))
    return ModelSignature(inputs=None, outputs=Schema([output]))


def _logged_files(client, model_id: str, path: str | None = None) -> list[str]:
    files = []
    for entry in client.list_logged_model_artifacts(model_id, path):
        if entry.is_dir:
            files.extend(_logged_files(client, model_id, entry.path))
        else:
            files.append(entry.path)
    return files


@contextlib.contextmanager
def _quiet_mlflow() -> Iterator[None]:
    """No progress bars, and none of MLflow's advice on type hints and input examples: the
    signature is given explicitly (see :func:`_signature`)."""
    saved = os.environ.get("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR")
    os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = "false"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            yield
    finally:
        if saved is None:
            del os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"]
        else:
            os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] = saved


# --- versions, tags, aliases ---------------------------------------------------------------


def list_versions(model: str | None = None) -> list[VersionInfo]:
    """Every version of ``model`` (default: every model d2t2 registered), oldest first."""
    with session().call("listing registered models") as client:
        out = []
        for name in _model_names(client, model):
            aliases: dict[str, list[str]] = {}
            for alias, version in _aliases(client, name).items():
                aliases.setdefault(str(version), []).append(alias)
            for mv in client.search_model_versions(f"name = '{name}'"):
                out.append(
                    VersionInfo(
                        name,
                        str(mv.version),
                        sorted(aliases.get(str(mv.version), [])),
                        dict(mv.tags),
                        mv.run_id,
                        model_id(mv),
                        int(mv.creation_timestamp or 0),
                    )
                )
    return sorted(out, key=lambda v: (v.name, int(v.version)))


def model_id(version) -> str | None:
    """The logged model behind a version: sqlite registries leave ``model_id`` empty, but a
    version made from a logged model has the source ``models:/<model id>``."""
    if getattr(version, "model_id", None):
        return version.model_id
    source = version.source or ""
    return source.removeprefix("models:/") if source.startswith("models:/m-") else None


def _model_names(client, model: str | None) -> list[str]:
    if model is not None:
        if not client.search_registered_models(f"name = '{model}'"):
            raise TrackingError(f"no registered model named {model!r} at {session().uri}")
        return [model]
    found = client.search_registered_models(f"tags.`{MANAGED}` = 'true'")
    return sorted(m.name for m in found)


def _aliases(client, name: str) -> dict[str, str]:
    # search_model_versions leaves ModelVersion.aliases empty; the registered model has them.
    aliases = client.get_registered_model(name).aliases
    return dict(aliases) if isinstance(aliases, Mapping) else {}


def promote(name: str, version: str, alias: str) -> None:
    """Point ``alias`` of model ``name`` at ``version`` (``models:/name@alias``)."""
    with session().call(f"setting alias {alias!r} of {name}") as client:
        client.get_model_version(name, str(version))  # a clear error for a missing version
        client.set_registered_model_alias(name, alias, str(version))


def resolve_versions(
    model: str | None = None, alias: str | None = None, all_versions: bool = False
) -> list[VersionRef]:
    """The versions a worker looks at: the alias's version (resolved now, once), every version,
    or (default) the latest version of each model."""
    with session().call("listing model versions") as client:
        refs = []
        for name in _model_names(client, model):
            if alias is not None:
                version = _aliases(client, name).get(alias)
                if version is None and model is not None:
                    raise TrackingError(f"model {name!r} has no alias {alias!r}")
                if version is not None:
                    refs.append(VersionRef(name, str(version)))
                continue
            versions = sorted(
                int(mv.version) for mv in client.search_model_versions(f"name = '{name}'")
            )
            chosen = versions if all_versions else versions[-1:]
            refs.extend(VersionRef(name, str(v)) for v in chosen)
    if alias is not None and not refs:
        raise TrackingError(f"no registered d2t2 model has an alias {alias!r}")
    return refs


def version_tags(ref: VersionRef) -> dict[str, str]:
    with session().call(f"reading {ref}") as client:
        return dict(client.get_model_version(ref.name, ref.version).tags)


def set_version_tags(ref: VersionRef, tags: Mapping[str, Any]) -> None:
    """Write ``tags`` on the version, one by one in their order (readers rely on it)."""
    with session().call(f"tagging {ref}") as client:
        for key, value in tags.items():
            upsert(client.set_model_version_tag, ref.name, ref.version, key, str(value))


def upsert(write, *args: Any) -> None:
    """An MLflow tag write (an upsert), once more if it lost a race: two writers creating the
    same new tag at once make the database's insert fail for one of them (MLflow answers 400,
    which it does not retry), and on the second try the tag exists and is updated."""
    from mlflow.exceptions import MlflowException

    try:
        write(*args)
    except MlflowException as err:
        if err.error_code != "BAD_REQUEST":
            raise
        write(*args)


def set_alias(name: str, alias: str, version: str) -> None:
    with session().call(f"setting alias {alias!r} of {name}") as client:
        client.set_registered_model_alias(name, alias, str(version))


def get_alias(name: str, alias: str) -> str | None:
    with session().call(f"reading aliases of {name}") as client:
        version = _aliases(client, name).get(alias)
    return None if version is None else str(version)


# --- downloads -----------------------------------------------------------------------------


def download_model(model_uri: str) -> Path:
    """A registered or logged d2t2 model (``models:/name@alias``, ``models:/name/3``,
    ``runs:/<id>/policy``) downloaded into a new temporary folder, removed when the process
    exits (at once if the model is refused): its bundle folder, checked as :func:`fetch_model`
    does."""
    folder = Path(tempfile.mkdtemp(prefix="d2t2-model-", dir=temp_root()))
    try:
        return fetch_model(model_uri, folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def fetch_model(model_uri: str, destination: Path) -> Path:
    """Download a model's files and return its bundle folder, without running or unpickling
    anything: a model holding any pickle, without d2t2's MLmodel metadata, or with missing
    files is refused with a :class:`ModelError` saying why."""
    import mlflow
    import yaml

    from d2t2.bundle import BUNDLE_FORMAT, PICKLE_SUFFIXES, read_manifest

    s = session()  # the fluent download reads the global tracking and registry URIs
    ref = model_uri
    try:
        with _quiet_mlflow(), mlflow_temp_folder():
            local = Path(
                mlflow.artifacts.download_artifacts(
                    artifact_uri=model_uri, dst_path=str(destination)
                )
            )
    except Exception as err:  # noqa: BLE001 - any download failure: the server, or the files
        if connection_failure(err) is not None:
            raise s.failure(f"downloading {ref}", err) from None
        check_reachable(s.uri)  # a server that answers nothing useful is not the model's fault
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ModelError(f"{ref}: its files cannot be downloaded ({first})") from None
    pickled = sorted(
        str(p.relative_to(local)) for p in local.rglob("*") if p.suffix.lower() in PICKLE_SUFFIXES
    )
    if pickled:
        raise ModelError(
            f"{ref}: refusing a model with pickle files ({', '.join(pickled)}); d2t2 models hold "
            "only safetensors, JSON and the pyfunc code file"
        )
    mlmodel = local / "MLmodel"
    if not mlmodel.is_file():
        raise ModelError(f"{ref}: files missing (no MLmodel in its artifacts)")
    try:
        spec = yaml.safe_load(mlmodel.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ModelError(f"{ref}: MLmodel is not valid YAML ({err})") from None
    if (
        not isinstance(spec, dict)
        or (spec.get("metadata") or {}).get("d2t2_format") != BUNDLE_FORMAT
    ):
        raise ModelError(f"{ref}: not a d2t2 policy (its MLmodel has no d2t2 metadata)")
    try:
        relative = spec["flavors"]["python_function"]["artifacts"]["bundle"]["path"]
    except (KeyError, TypeError):
        raise ModelError(f"{ref}: its MLmodel names no bundle artifact") from None
    bundle = (local / str(relative)).resolve()
    if not bundle.is_relative_to(local.resolve()):
        raise ModelError(f"{ref}: its bundle path {relative!r} leaves the model folder")
    try:
        read_manifest(bundle)
    except ModelError as err:
        raise ModelError(f"{ref}: {err}") from None
    return bundle


# --- temporary folders ---------------------------------------------------------------------

_TEMP_PREFIX = "d2t2-tmp-"
_temp_root: Path | None = None


def temp_root() -> Path:
    """This process's folder for temporary downloads under the system's temp folder, removed at
    exit. Its name carries the pid (and pid namespace), so that a later process can tell the
    folders of killed processes and remove them."""
    global _temp_root
    if _temp_root is not None and _temp_root.is_dir():
        return _temp_root
    base = Path(tempfile.gettempdir())
    namespace = "".join(c for c in pid_namespace() if c.isdigit()) or "0"
    _remove_dead_roots(base, namespace)
    _temp_root = Path(tempfile.mkdtemp(prefix=f"{_TEMP_PREFIX}{namespace}-{os.getpid()}-"))
    atexit.register(shutil.rmtree, _temp_root, True)
    return _temp_root


def _remove_dead_roots(base: Path, namespace: str) -> None:
    for folder in base.glob(f"{_TEMP_PREFIX}{namespace}-*-*"):
        pid = folder.name.removeprefix(f"{_TEMP_PREFIX}{namespace}-").split("-")[0]
        # Same host and namespace by construction (the name says so): only the pid is left.
        if pid.isdigit() and process_gone(socket.gethostname(), pid, "", time.time(), 1.0):
            shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def mlflow_temp_folder() -> Iterator[None]:
    """Point ``tempfile`` at this process's temp root while MLflow works: the folders it makes
    and does not remove (downloads of a ``models:/`` URI, a refused model's files) go where the
    exit handler removes them."""
    saved = tempfile.tempdir
    tempfile.tempdir = str(temp_root())
    try:
        yield
    finally:
        tempfile.tempdir = saved
