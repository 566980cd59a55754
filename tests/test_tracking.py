"""Tracking and registry (issue 6 items 2, 3, 5): what `d2t2 run` logs and registers in MLflow,
against the embedded sqlite default and a real `mlflow server`; the pyfunc's predict; errors."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import mlflow
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from d2t2 import tracking
from d2t2.bundle import PICKLE_SUFFIXES, load_bundle
from d2t2.cli import main
from d2t2.errors import TrackingError
from d2t2.pipeline import run_pipeline
from d2t2.serving import History, predict_actions
from tests.mlflow_server import free_port, on_the_server


def use_trained_cache(monkeypatch, trained, uri: str | None = None) -> None:
    """Reuse the session's dataset and stage cache; log to ``uri`` (default: this test's own
    sqlite store, set by conftest)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", trained.env["MINARI_DATASETS_PATH"])
    monkeypatch.setenv("D2T2_HOME", trained.env["D2T2_HOME"])
    if uri is not None:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)


def client_for(uri: str) -> MlflowClient:
    # both global URIs: an earlier test's tracking session may have set them (set_*_uri wins
    # over MLFLOW_TRACKING_URI), and `models:/` URIs resolve through the registry one
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    return MlflowClient(uri, uri)


def model_id_of(version) -> str:
    return version.model_id or version.source.removeprefix("models:/")


def logged_files(client, model_id, path=None) -> list[str]:
    out = []
    for entry in client.list_logged_model_artifacts(model_id, path):
        out += logged_files(client, model_id, entry.path) if entry.is_dir else [entry.path]
    return out


# --- what a pipeline run leaves in MLflow ----------------------------------------------------


def test_pipeline_run_logs_config_dataset_code_stages_and_registers(trained_pipeline):
    uri = trained_pipeline.env["MLFLOW_TRACKING_URI"]
    result = trained_pipeline.result
    tracked = result.tracking
    client = client_for(uri)
    run = client.get_run(tracked.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["method"] == "d2t2"
    assert run.data.params["stages.policy.trainer.max_steps"] == "4"
    assert run.data.tags["d2t2.dataset.digest"] == result.dataset_digest
    assert run.data.tags["d2t2.version"]
    assert run.inputs.dataset_inputs[0].dataset.digest == result.dataset_digest
    artifacts = {a.path for a in client.list_artifacts(tracked.run_id, "config")}
    assert "config/experiment.yaml" in artifacts
    plots = {a.path for a in client.list_artifacts(tracked.run_id, "plots")}
    assert "plots/training.png" in plots
    # every stage fit is a child run with per-step metrics and the stage YAML
    assert set(tracked.stage_runs) == {"value", "guidance", "latent", "policy"}
    for name, stage_run_id in tracked.stage_runs.items():
        stage_run = client.get_run(stage_run_id)
        assert stage_run.data.tags["mlflow.parentRunId"] == tracked.run_id
        assert stage_run.data.tags["d2t2.stage_key"] == result.stages[name].key
        assert stage_run.info.status == "FINISHED"
        if name != "value":  # IQL logs per update, the others per step
            history = client.get_metric_history(stage_run_id, "train/loss_step")
            assert [m.step for m in history] == [0, 1, 2, 3]
        names = {a.path for a in client.list_artifacts(stage_run_id, "config")}
        assert names == {"config/stage.yaml"}
    # the registered version: pyfunc from code + the bundle, no pickle anywhere
    registered = tracked.registered
    assert (registered.name, registered.version) == ("tailgate-d2t2", "1")
    version = client.get_model_version("tailgate-d2t2", "1")
    assert version.run_id == tracked.run_id
    assert version.tags["d2t2.dataset.digest"] == result.dataset_digest
    files = logged_files(client, model_id_of(version))
    assert not [f for f in files if f.endswith(PICKLE_SUFFIXES)], files
    assert any(f.endswith("pyfunc_model.py") for f in files)
    assert any(f.endswith("policy.safetensors") for f in files)
    assert any(f.endswith("manifest.json") for f in files)


def test_pyfunc_predicts_one_action_per_history_as_the_policy_does(trained_pipeline, monkeypatch):
    """The registered model, loaded by MLflow, gives the action the trained policy gives on
    the same dataset window (conditioning recomputed from g_zeta and the VAE, as at training)."""
    from d2t2.data.sources import load_trajectories
    from d2t2.data.windows import gather_windows

    use_trained_cache(monkeypatch, trained_pipeline, trained_pipeline.env["MLFLOW_TRACKING_URI"])
    result = trained_pipeline.result
    bundle = load_bundle(result.bundle_path)
    k = bundle.manifest["context_length"]
    store = load_trajectories(result.dataset_id)
    with np.load(result.stages["latent"].directory / "labels.npz") as saved:
        store = store.with_labels(latent=saved["latent"].astype(np.float32))
    episode = int(np.argmax(store.episode_lengths))
    start = int(store.episode_starts[episode])
    steps = [0, 2, k + 3]  # before and after the context window fills
    histories = [
        History(
            store.observations[start : start + t + 1],
            store.actions[start : start + t],
            store.rewards[start : start + t],
        )
        for t in steps
    ]
    ours = predict_actions(bundle, histories)
    windows = gather_windows(store, np.array([start + t for t in steps]), k)
    import torch

    tensors = {n: torch.from_numpy(np.ascontiguousarray(a)) for n, a in windows.items()}
    expected = bundle.modules["policy"].predict_action(tensors).numpy()
    np.testing.assert_allclose(ours, expected, rtol=1e-5, atol=1e-6)

    client_for(trained_pipeline.env["MLFLOW_TRACKING_URI"])
    model = mlflow.pyfunc.load_model("models:/tailgate-d2t2/1")
    rows = [
        {
            "observations": h.observations.tolist(),
            "actions": h.actions.tolist(),
            "rewards": h.rewards.tolist(),
        }
        for h in histories
    ]
    import pandas as pd

    for model_input in (rows, pd.DataFrame(rows)):
        actions = model.predict(model_input)
        assert actions.shape == (3, 1)
        np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    first = model.predict({"observations": rows[0]["observations"]})  # one history, t = 0
    np.testing.assert_allclose(first, expected[:1], rtol=1e-5, atol=1e-6)


@on_the_server
def test_run_against_a_server_logs_stage_runs_and_registers(
    trained_pipeline, mlflow_server, monkeypatch, capsys
):
    use_trained_cache(monkeypatch, trained_pipeline, mlflow_server.url)
    # Only the policy retrains (its key changes); the cached stages are linked, not retrained.
    overrides = [*trained_pipeline.overrides, "stages.policy.params.n_layer=1"]
    code = main(["run", "tailgate-d2t2", *overrides, "--smoke", "--no-progress", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    name, version = summary["registered_model"]["name"], summary["registered_model"]["version"]
    client = client_for(mlflow_server.url)
    run = client.get_run(summary["mlflow"]["run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.tags["d2t2.stage.policy.cached"] == "false"
    children = client.search_runs(
        [run.info.experiment_id], f"tags.`mlflow.parentRunId` = '{run.info.run_id}'"
    )
    assert [c.data.tags["d2t2.stage"] for c in children] == ["policy"]
    model_version = client.get_model_version(name, version)
    files = logged_files(client, model_id_of(model_version))
    assert not [f for f in files if f.endswith(PICKLE_SUFFIXES)]
    # served artifacts: the pyfunc loads over HTTP and predicts
    model = mlflow.pyfunc.load_model(f"models:/{name}/{version}")
    assert model.predict({"observations": [[0.0, 10.0, 15.0, 9.0]]}).shape == (1, 1)


# --- the registry commands ---------------------------------------------------------------------


def test_models_list_and_promote(trained_pipeline, monkeypatch, capsys):
    use_trained_cache(monkeypatch, trained_pipeline)
    tracking.log_pipeline(trained_pipeline.result)  # version 1 in this test's store
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    assert "tailgate-d2t2" in out and "not evaluated" in out
    assert main(["models", "promote", "tailgate-d2t2", "1", "champion"]) == 0
    client = client_for(tracking.tracking_uri())
    assert str(client.get_model_version_by_alias("tailgate-d2t2", "champion").version) == "1"
    assert main(["models", "list", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert listing[0]["aliases"] == ["champion"]
    assert main(["models", "promote", "tailgate-d2t2", "7", "champion"]) == 2
    assert "tailgate-d2t2" in capsys.readouterr().err


# --- errors ------------------------------------------------------------------------------------


def test_unreachable_server_is_one_line_before_anything_runs(monkeypatch, tmp_path, capsys):
    uri = f"http://127.0.0.1:{free_port()}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("D2T2_HOME", str(tmp_path / "home"))
    assert main(["run", "gambling-bc", "--smoke", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and uri in err and "MLFLOW_TRACKING_URI" in err
    assert not (tmp_path / "home").exists()  # no dataset, no stage, no bundle
    with pytest.raises(TrackingError, match="unreachable"):
        run_pipeline("gambling-bc", smoke=True, progress=False)  # fails at the first stage
    assert not list((tmp_path / "home").glob("stages/*/*/done.json"))
    assert main(["worker", "--once"]) == 2
    assert main(["models", "list"]) == 2


def test_a_read_only_database_is_one_line(mlflow_template_db, tmp_path):
    """Issue 32: a store the process may read but not write (here sqlite's read-only mode; a
    read-only file for a non-root user says the same) ends the run in one line naming the
    cause - not MLflow's logged traceback and SQLAlchemy's autoflush line."""
    import shutil

    database = tmp_path / "mlflow.db"
    shutil.copyfile(mlflow_template_db, database)
    env = {
        **os.environ,
        "MLFLOW_TRACKING_URI": f"sqlite:///file:{database}?mode=ro&uri=true",
        "D2T2_HOME": str(tmp_path / "home"),
    }
    done = subprocess.run(
        [sys.executable, "-m", "d2t2.cli", "run", "gambling-bc", "--smoke", "--no-progress"],
        env=env,
        # MLflow makes the folder of a sqlite path that is not a plain one (here "file:/...")
        # relative to the working directory: keep it in the test's folder
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "attempt to write a readonly database" in lines[0] and "writable" in lines[0]


def test_a_failed_registration_leaves_no_version_and_a_failed_run(trained_pipeline, monkeypatch):
    from mlflow.exceptions import MlflowException

    use_trained_cache(monkeypatch, trained_pipeline)

    def refuse(*args, **kwargs):
        raise MlflowException("simulated registry outage")

    with monkeypatch.context() as patched:
        patched.setattr(MlflowClient, "create_model_version", refuse)
        with pytest.raises(TrackingError, match="simulated registry outage"):
            tracking.log_pipeline(trained_pipeline.result)
    client = client_for(tracking.tracking_uri())
    assert client.search_model_versions("name = 'tailgate-d2t2'") == []
    runs = client.search_runs([client.get_experiment_by_name("d2t2").experiment_id])
    assert [r.info.status for r in runs] == ["FAILED"]


def test_a_version_left_by_a_run_killed_after_registering_is_removed_next_time(
    trained_pipeline, monkeypatch
):
    use_trained_cache(monkeypatch, trained_pipeline)
    real = MlflowClient.create_model_version

    def register_then_die(self, *args, **kwargs):
        real(self, *args, **kwargs)
        raise KeyboardInterrupt  # killed between registering and finishing the run

    with monkeypatch.context() as patched:
        patched.setattr(MlflowClient, "create_model_version", register_then_die)
        with pytest.raises(KeyboardInterrupt):
            tracking.log_pipeline(trained_pipeline.result)
    client = client_for(tracking.tracking_uri())
    [orphan] = client.search_model_versions("name = 'tailgate-d2t2'")
    assert client.get_run(orphan.run_id).info.status == "FAILED"

    tracked = tracking.log_pipeline(trained_pipeline.result)  # the rerun
    versions = client.search_model_versions("name = 'tailgate-d2t2'")
    assert [str(v.version) for v in versions] == [tracked.registered.version]
    assert tracked.registered.version != str(orphan.version)
    assert client.get_run(versions[0].run_id).info.status == "FINISHED"


def test_a_file_store_uri_is_refused_clearly(monkeypatch):
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    with pytest.raises(TrackingError, match="sqlite:///"):
        tracking.check_reachable("file:///tmp/mlruns")


def _open_store(uri: str) -> str:
    os.environ["MLFLOW_TRACKING_URI"] = uri
    return tracking.session().client.create_experiment(f"race-{os.getpid()}")


def test_processes_opening_a_new_sqlite_store_at_once_all_succeed(tmp_path):
    """A fresh sqlite store is migrated on first open; concurrent first opens must not race."""
    import multiprocessing

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with multiprocessing.get_context("spawn").Pool(4) as pool:
        ids = pool.map(_open_store, [uri] * 4)
    assert len(set(ids)) == 4
    assert len(MlflowClient(tracking_uri=uri).search_experiments()) >= 4


# --- outages, orphans, temporary files (issue 14 items 6 and 8) --------------------------------


class _Unavailable(BaseHTTPRequestHandler):
    """An MLflow server that passes its health check, then answers every call 503."""

    def do_GET(self):
        self._answer()

    def do_POST(self):
        self._answer()

    def _answer(self):
        healthy = self.path == "/health"
        if not healthy:
            self.server.calls.append(self.path)
        body = b"OK" if healthy else b"unavailable"
        self.send_response(200 if healthy else 503)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("user_retries", [None, "1"])
def test_a_server_that_stops_answering_gives_up_within_a_minute_in_one_line(
    user_retries, monkeypatch
):
    """MLflow's own defaults retry a dead server for ~8 minutes; d2t2 sets a bound (4 attempts
    of at most 10 s and 12 s of backoff, plus jitter) unless the user set one."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Unavailable)
    server.calls = []
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    for setting in ("MAX_RETRIES", "BACKOFF_FACTOR", "BACKOFF_JITTER", "TIMEOUT"):
        monkeypatch.delenv(f"MLFLOW_HTTP_REQUEST_{setting}", raising=False)
    if user_retries is not None:
        monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", user_retries)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    waits: list[float] = []
    monkeypatch.setattr(time, "sleep", waits.append)  # urllib3's backoff, recorded, not waited
    try:
        with pytest.raises(TrackingError) as caught:
            tracking.list_versions()
    finally:
        server.shutdown()
    message = str(caught.value)
    assert len(message.splitlines()) == 1 and uri in message and "503" in message
    attempts = 1 + int(user_retries or 3)
    assert len(server.calls) == attempts and len(set(server.calls)) == 1
    worst_case = sum(waits) + attempts * float(os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"])
    assert worst_case <= 60


@on_the_server
def test_a_server_gone_mid_training_stops_the_run_in_one_line(mlflow_server, monkeypatch, capsys):
    from lightning.pytorch.loggers import MLFlowLogger

    from tests.mlflow_server import CuttableProxy

    server = CuttableProxy(mlflow_server.url)  # the session's server, behind a plug to pull
    monkeypatch.setenv("MLFLOW_TRACKING_URI", server.url)
    # Set by the user, so kept: no backoff keeps the test short.
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "0")
    log_metrics = MLFlowLogger.log_metrics

    def server_goes_away(self, *args, **kwargs):
        server.cut()
        return log_metrics(self, *args, **kwargs)

    monkeypatch.setattr(MLFlowLogger, "log_metrics", server_goes_away)
    every_step = "stages.policy.trainer.log_every_n_steps=1"
    try:
        code = main(["run", "gambling-bc", every_step, "--smoke", "--no-progress"])
    finally:
        server.cut()
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert server.url in last and "stopped answering" in last and "metrics" in last


KILLED_PROCESS = """
from d2t2 import tracking
print(tracking.start_sweep_run("orphan", {}, "sweep: file"), flush=True)
import time
time.sleep(600)
"""


def test_runs_left_running_by_a_killed_process_are_marked_failed_by_the_next_one(tmp_path):
    process = subprocess.Popen(
        [sys.executable, "-c", KILLED_PROCESS], stdout=subprocess.PIPE, text=True
    )
    try:
        killed = process.stdout.readline().strip()
    finally:
        process.kill()
        process.wait()
    client = client_for(tracking.tracking_uri())
    experiment = client.get_experiment_by_name("d2t2").experiment_id
    now = int(time.time() * 1000)

    def elsewhere(hours_ago: float) -> str:
        tags = {"d2t2.kind": "stage", "d2t2.host": "another-host", "d2t2.pid": "1"}
        run = client.create_run(experiment, start_time=now - int(hours_ago * 3.6e6), tags=tags)
        return run.info.run_id

    old, young = elsewhere(25), elsewhere(1)
    not_ours = client.create_run(experiment).info.run_id  # no d2t2 tags: never touched
    alive = {"d2t2.kind": "stage", "d2t2.host": socket.gethostname()}
    live = client.create_run(experiment, tags={**alive, "d2t2.pid": str(os.getppid())})
    live = live.info.run_id
    # The next command that opens the experiment (here: a sweep starting).
    tracking.start_sweep_run("next", {}, "sweep: file")
    status = {r: client.get_run(r).info.status for r in (killed, old, young, not_ours, live)}
    assert status == {
        killed: "FAILED",
        old: "FAILED",
        young: "RUNNING",
        not_ours: "RUNNING",
        live: "RUNNING",
    }
    tags = client.get_run(killed).data.tags
    assert tags["d2t2.host"] == socket.gethostname() and tags["d2t2.pid"] == str(process.pid)
    reason = tags["d2t2.error"]
    assert reason.startswith("abandoned") and f"{socket.gethostname()}:{process.pid}" in reason
    assert "24 h" in client.get_run(old).data.tags["d2t2.error"]


DOWNLOADS = """
import sys
from d2t2 import tracking
from d2t2.errors import ModelError
bundle = tracking.download_model("models:/tailgate-d2t2/1")
assert (bundle / "manifest.json").is_file()
try:
    tracking.download_model("models:/tailgate-d2t2/2")
except ModelError as err:
    print("refused", err)
"""


def test_downloaded_and_refused_models_leave_no_temporary_files(
    trained_pipeline, monkeypatch, tmp_path
):
    use_trained_cache(monkeypatch, trained_pipeline)
    tracking.log_pipeline(trained_pipeline.result)  # version 1 in this test's store
    client = client_for(tracking.tracking_uri())
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "MLmodel").write_text("flavors: {}\n")
    (pickled / "python_model.pkl").write_bytes(b"not loaded")
    run = client.create_run(client.get_experiment_by_name("d2t2").experiment_id)
    client.log_artifacts(run.info.run_id, str(pickled), "model")
    client.create_model_version("tailgate-d2t2", f"{run.info.artifact_uri}/model", run.info.run_id)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    out = subprocess.run(
        [sys.executable, "-c", DOWNLOADS],
        env={**os.environ, "TMPDIR": str(scratch)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "refused" in out.stdout and "pickle" in out.stdout
    assert list(scratch.iterdir()) == []
