"""Every test runs offline, with its own Minari and MLflow locations under a temporary folder."""

from __future__ import annotations

import pytest
import torch

# Tests run tiny models, where a second intra-op thread only adds contention (pytest-xdist
# already runs one worker per core): one thread keeps each step fast and timings stable.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _isolated_storage(tmp_path_factory, monkeypatch):
    root = tmp_path_factory.mktemp("storage")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("D2T2_OFFLINE", "1")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    monkeypatch.setenv("D2T2_HOME", str(root / "d2t2"))
    yield root


# --- MLflow ----------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def mlflow_template_db(tmp_path_factory):
    """An empty MLflow database, migrated once per session (see tests/mlflow_server.py)."""
    from tests.mlflow_server import migrated_database

    return migrated_database(tmp_path_factory.mktemp("mlflow-template") / "mlflow.db")


@pytest.fixture(autouse=True)
def _migrated_mlflow_db(_isolated_storage, mlflow_template_db):
    # Each test's own database starts as a copy: migrating a new one costs MLflow seconds.
    import shutil

    shutil.copyfile(mlflow_template_db, _isolated_storage / "mlflow.db")


@pytest.fixture(scope="session")
def trained_pipeline(tmp_path_factory, mlflow_template_db):
    """One smoke ``tailgate-d2t2`` run (continuous actions, every D2T2 stage), trained, logged
    and registered once per session in a sqlite store of its own. Tests that point
    ``D2T2_HOME`` and ``MINARI_DATASETS_PATH`` at ``.env`` reuse its dataset and stage cache."""
    import shutil
    from types import SimpleNamespace

    from d2t2.pipeline import run_pipeline

    root = tmp_path_factory.mktemp("trained")
    shutil.copyfile(mlflow_template_db, root / "mlflow.db")
    env = {
        "MINARI_DATASETS_PATH": str(root / "minari"),
        "D2T2_HOME": str(root / "d2t2"),
        "MLFLOW_TRACKING_URI": f"sqlite:///{root / 'mlflow.db'}",
    }
    with pytest.MonkeyPatch.context() as mp:
        for key, value in env.items():
            mp.setenv(key, value)
        # Every step logged: the per-step metric histories are what the tests look at.
        every_step = [f"stages.{s}.trainer.log_every_n_steps=1" for s in TRAINED_STAGES]
        result = run_pipeline("tailgate-d2t2", every_step, smoke=True, progress=False)
    return SimpleNamespace(root=root, env=env, result=result, overrides=every_step)


TRAINED_STAGES = ("value", "guidance", "latent", "policy")


@pytest.fixture(scope="session")
def postgres_mlflow_server(tmp_path_factory):
    """A real ``mlflow server`` on a PostgreSQL database (tests/postgres.py), as docs/deploy.md
    runs it; skips where no PostgreSQL server can start. Tests that use it are marked
    ``tests.postgres.on_postgres``."""
    from tests.mlflow_server import start_server
    from tests.postgres import postgres_missing, start_postgres

    missing = postgres_missing()
    if missing:
        pytest.skip(missing)
    database = start_postgres()
    try:
        server = start_server(tmp_path_factory.mktemp("mlflow-pg"), backend_uri=database.uri)
        yield server
        server.stop()
    finally:
        database.stop()


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory, mlflow_template_db):
    """A real ``mlflow server`` on 127.0.0.1 (sqlite backend, served artifacts) for the session;
    tests that use it are marked ``tests.mlflow_server.on_the_server``."""
    from tests.mlflow_server import start_server

    server = start_server(tmp_path_factory.mktemp("mlflow-server"), mlflow_template_db)
    yield server
    server.stop()
