"""Issue 32 item 6: the stack docs/deploy.md runs - an ``mlflow server`` on PostgreSQL - under a
pipeline and a smoke sweep, as a user runs them (the workers' race on it is in
tests/test_worker.py). Skipped where no PostgreSQL server can start (tests/postgres.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
from mlflow.tracking import MlflowClient

from d2t2 import tracking
from d2t2.cli import main
from tests.postgres import on_postgres

REPO = Path(__file__).resolve().parents[1]

pytestmark = [on_postgres, pytest.mark.slow]


def test_a_pipeline_logs_and_registers_on_postgres(postgres_mlflow_server, monkeypatch, capsys):
    url = postgres_mlflow_server.url
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    code = main(["run", "frozenlake-d2t2-steer-n", "--smoke", "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    client = MlflowClient(url, url)
    run = client.get_run(summary["mlflow"]["run_id"])
    assert run.info.status == "FINISHED"
    children = client.search_runs(
        [run.info.experiment_id], f"tags.`mlflow.parentRunId` = '{run.info.run_id}'"
    )
    assert sorted(c.data.tags["d2t2.stage"] for c in children) == ["guidance", "policy", "value"]
    name, version = summary["registered_model"]["name"], summary["registered_model"]["version"]
    assert client.get_model_version(name, version).status == "READY"
    # the version loads back through the server (served artifacts) and acts
    model = mlflow.pyfunc.load_model(f"models:/{name}/{version}")
    one_hot = [[1.0] + [0.0] * 15]
    assert model.predict({"observations": one_hot}).shape == (1,)


def test_a_smoke_sweep_reports_every_trial_on_postgres(
    postgres_mlflow_server, tmp_path, monkeypatch
):
    url = postgres_mlflow_server.url
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    env = {**os.environ, "MLFLOW_TRACKING_URI": url, "D2T2_HOME": str(tmp_path / "home")}
    env["D2T2_RAY_NUM_CPUS"] = "2"
    done = subprocess.run(
        [sys.executable, "-m", "d2t2.cli", "sweep", str(REPO / "sweeps" / "smoke.yaml"), "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    outcome = json.loads(done.stdout.strip().splitlines()[-1])
    assert outcome["trials"] == 4 and not outcome["failed"] and not outcome["interrupted"]
    children = tracking.child_runs(outcome["parent_run_id"])
    assert len(children) == 4 and all(c["status"] == "FINISHED" for c in children)
