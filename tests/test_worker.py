"""`d2t2 worker` (issue 6 items 4, 5): evaluates registered versions exactly once per evaluation
config, survives being killed, refuses pickled or foreign versions without running them."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import yaml
from mlflow.tracking import MlflowClient

from d2t2 import tracking, worker
from d2t2.cli import main
from d2t2.errors import TrackingError
from d2t2.worker import run_worker
from tests.mlflow_server import on_the_server
from tests.postgres import on_postgres

MODEL = "tailgate-d2t2"


@pytest.fixture
def registered(trained_pipeline, monkeypatch):
    """Version 1 of the session's smoke policy in this test's own registry."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", trained_pipeline.env["MINARI_DATASETS_PATH"])
    monkeypatch.setenv("D2T2_HOME", trained_pipeline.env["D2T2_HOME"])
    return register(trained_pipeline)


def register(trained_pipeline) -> tracking.RegisteredVersion:
    return tracking.log_pipeline(trained_pipeline.result).registered


def client() -> MlflowClient:
    uri = tracking.tracking_uri()
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)  # an earlier test's session may have set another one
    return MlflowClient(uri, uri)


def evaluation_runs(version: str) -> list:
    experiment = client().get_experiment_by_name(tracking.EVALUATION_EXPERIMENT)
    if experiment is None:
        return []
    runs = client().search_runs([experiment.experiment_id], f"tags.`d2t2.version_of` = '{version}'")
    return sorted(runs, key=lambda r: r.info.start_time)


def version_tags(version: str) -> dict[str, str]:
    return dict(client().get_model_version(MODEL, version).tags)


def eval_tags(version: str) -> dict[str, str]:
    """The worker's tags of the (only) evaluation config used, without its hash."""
    tags = {k: v for k, v in version_tags(version).items() if k.startswith("d2t2.eval.")}
    return {k.split(".", 3)[3]: v for k, v in tags.items()}


class FakeEngine:
    """Stands in for the evaluation engine where the test is about the worker's bookkeeping."""

    def __init__(self, scores=(1.0,)):
        self.calls: list[Path] = []
        self.scores = list(scores)

    def __call__(self, bundle, settings, out_dir, progress):
        self.calls.append(Path(bundle))
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "episodes.json").write_text("[]")
        score = self.scores[min(len(self.calls), len(self.scores)) - 1]
        return {"return_mean": score, "return_se": 0.0}, "fake-engine"


@pytest.fixture
def fake_engine(monkeypatch):
    engine = FakeEngine()
    monkeypatch.setattr(worker, "_evaluate", engine)
    return engine


# --- the real engine, both backends ---------------------------------------------------------


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("server", marks=on_the_server)])
def test_worker_evaluates_each_version_once_and_records_the_result(
    backend, trained_pipeline, monkeypatch, capsys, request
):
    if backend == "server":
        monkeypatch.setenv("MLFLOW_TRACKING_URI", request.getfixturevalue("mlflow_server").url)
        # one server for the session: a model name of this test's own
        monkeypatch.setattr(trained_pipeline.result.config, "registered_model_name", "worker-srv")
    monkeypatch.setenv("MINARI_DATASETS_PATH", trained_pipeline.env["MINARI_DATASETS_PATH"])
    monkeypatch.setenv("D2T2_HOME", trained_pipeline.env["D2T2_HOME"])
    name = register(trained_pipeline).name
    assert main(["worker", "--once", "--model", name, "--no-progress", "--json"]) == 0
    [outcome] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert outcome["state"] == "evaluated", outcome
    c = client()
    run = c.get_run(outcome["run_id"])
    assert run.info.status == "FINISHED"
    assert run.data.tags["d2t2.model"] == name and run.data.tags["d2t2.version_of"] == "1"
    assert run.data.params["episodes"] == "2"  # the version's own (smoke) evaluation config
    assert "return_mean" in run.data.metrics
    files = {a.path for a in c.list_artifacts(run.info.run_id, "results")}
    assert {"results/metrics.json", "results/episodes.json"} <= files
    tags = {
        k.split(".", 3)[3]: v
        for k, v in c.get_model_version(name, "1").tags.items()
        if k.startswith("d2t2.eval.")
    }
    assert tags["status"] == "done" and tags["run_id"] == run.info.run_id
    assert float(tags["return_mean"]) == pytest.approx(run.data.metrics["return_mean"], rel=1e-5)
    # a rerun evaluates nothing new
    again = run_worker(model=name, echo=lambda line: None)
    assert [o.state for o in again] == ["done"]
    experiment = c.get_experiment_by_name(tracking.EVALUATION_EXPERIMENT).experiment_id
    runs = c.search_runs([experiment], f"tags.`d2t2.model` = '{name}'")
    assert len(runs) == 1
    if backend == "server":
        return
    # other settings are another result (and --episodes overrides the version's config)
    other = run_worker(model=name, episodes=3, echo=lambda line: None)
    assert [o.state for o in other] == ["evaluated"]
    assert other[0].metrics["episodes"] == 3


# --- crashes and concurrency ------------------------------------------------------------------

HANGING_WORKER = """
import time
import d2t2.worker as w
w._evaluate = lambda *args, **kwargs: time.sleep(600)  # killed while evaluating
w.run_worker(echo=lambda line: None)
"""


def test_a_worker_killed_mid_evaluation_is_redone_to_exactly_one_result(registered, fake_engine):
    process = subprocess.Popen([sys.executable, "-c", HANGING_WORKER], env=dict(os.environ))
    try:
        deadline = time.monotonic() + 120
        while eval_tags("1").get("status") != "running":
            assert process.poll() is None, "the worker exited before claiming"
            assert time.monotonic() < deadline, "the worker never claimed the version"
            time.sleep(0.3)
        claim = eval_tags("1")
        assert claim["worker"].endswith(f":{process.pid}")
    finally:
        process.kill()
        process.wait()
    [outcome] = run_worker(echo=lambda line: None)
    assert outcome.state == "evaluated" and len(fake_engine.calls) == 1
    runs = evaluation_runs("1")
    assert [r.info.status for r in runs] == ["FAILED", "FINISHED"]
    assert runs[0].info.run_id == claim["run_id"]
    assert "abandoned" in runs[0].data.tags[tracking.ERROR]
    assert eval_tags("1")["run_id"] == runs[1].info.run_id
    assert run_worker(echo=lambda line: None)[0].state == "done"


def test_a_finished_run_whose_tags_were_never_written_is_adopted(registered, fake_engine):
    [first] = run_worker(echo=lambda line: None)
    # As if killed between marking the run FINISHED and tagging the version done:
    prefix = next(k for k in version_tags("1") if k.endswith(".status")).removesuffix("status")
    tracking.set_version_tags(
        tracking.VersionRef(MODEL, "1"),
        {prefix + "status": "running", prefix + "worker": f"{socket.gethostname()}:0"},
    )
    [again] = run_worker(echo=lambda line: None)
    assert again.state == "done" and again.run_id == first.run_id
    assert len(fake_engine.calls) == 1 and len(evaluation_runs("1")) == 1
    assert eval_tags("1")["status"] == "done"


def test_a_live_claim_is_left_alone_and_an_expired_one_is_redone(registered, fake_engine):
    ref = tracking.VersionRef(MODEL, "1")
    h = worker.resolve_settings(version_tags("1"), {}).hash
    claimed = tracking.start_evaluation_run(ref, h, {}, {})
    live = f"{socket.gethostname()}:{os.getppid()}"  # a process that is alive
    tracking.claim(ref, h, 1, claimed, worker=live, claimed=time.time() - 7200)
    assert [o.state for o in run_worker(stale_after=3 * 3600, echo=lambda line: None)] == ["busy"]
    assert fake_engine.calls == []
    outcomes = run_worker(stale_after=3600, echo=lambda line: None)
    assert [o.state for o in outcomes] == ["evaluated"]
    runs = evaluation_runs("1")
    assert [r.info.run_id for r in runs][0] == claimed
    assert [r.info.status for r in runs] == ["FAILED", "FINISHED"]
    assert "1 h limit" in runs[0].data.tags[tracking.ERROR]
    assert [c.attempt for c in tracking.claims(ref, h)] == [1, 2]


# --- refused versions -------------------------------------------------------------------------


class _Payload:
    """Unpickling this creates ``marker``: proof that something ran the pickle."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _version_from_folder(folder: Path) -> str:
    """Register ``folder`` as a new version of MODEL (artifacts of a run of its own)."""
    c = client()
    experiment = c.get_experiment_by_name(tracking.TRAINING_EXPERIMENT).experiment_id
    run = c.create_run(experiment)
    c.log_artifacts(run.info.run_id, str(folder), "model")
    source = f"{run.info.artifact_uri}/model"
    return str(c.create_model_version(MODEL, source, run.info.run_id).version)


def test_pickled_foreign_and_missing_versions_fail_with_a_reason_and_never_run(
    registered, fake_engine, tmp_path
):
    good = Path(
        mlflow.artifacts.download_artifacts(f"models:/{MODEL}/1", dst_path=str(tmp_path / "v1"))
    )
    marker = tmp_path / "unpickled.marker"
    payload = pickle.dumps(_Payload(marker))
    # the premise: loading this pickle would run code
    pickle.loads(pickle.dumps(_Payload(tmp_path / "premise.marker")))
    assert (tmp_path / "premise.marker").exists()

    pickled = tmp_path / "pickled"
    shutil.copytree(good, pickled)
    spec = yaml.safe_load((pickled / "MLmodel").read_text())
    spec["flavors"]["python_function"].update(
        loader_module="mlflow.pyfunc.model", python_model="python_model.pkl"
    )
    (pickled / "MLmodel").write_text(yaml.safe_dump(spec))
    (pickled / "python_model.pkl").write_bytes(payload)  # what a cloudpickled pyfunc holds
    foreign = tmp_path / "foreign"
    shutil.copytree(good, foreign)
    spec = yaml.safe_load((foreign / "MLmodel").read_text())
    spec.pop("metadata")
    (foreign / "MLmodel").write_text(yaml.safe_dump(spec))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "README").write_text("no model here")

    versions = {
        _version_from_folder(pickled): "pickle",
        _version_from_folder(foreign): "not a d2t2 policy",
        _version_from_folder(empty): "files missing",
    }
    outcomes = run_worker(all_versions=True, echo=lambda line: None)
    states = {o.ref.version: (o.state, o.error or "") for o in outcomes}
    assert states["1"][0] == "evaluated"
    for version, reason in versions.items():
        state, error = states[version]
        assert state == "failed" and reason in error, (version, error)
        tags = eval_tags(version)
        assert tags["status"] == "failed" and reason in tags["error"]
        assert [r.info.status for r in evaluation_runs(version)] == ["FAILED"]
    assert len(fake_engine.calls) == 1  # only the good version reached the engine
    assert not marker.exists()
    # failed versions are not retried on the next pass
    again = run_worker(all_versions=True, echo=lambda line: None)
    assert sorted(o.state for o in again) == ["done", "refused", "refused", "refused"]
    assert len(fake_engine.calls) == 1 and not marker.exists()


# --- aliases ------------------------------------------------------------------------------------


def test_an_alias_is_fixed_at_start_and_promote_best_moves_it(
    registered, trained_pipeline, monkeypatch
):
    register(trained_pipeline)  # version 2
    tracking.promote(MODEL, "1", "champion")

    def moving(bundle, settings, out_dir, progress):
        tracking.set_alias(MODEL, "champion", "2")  # moved while the worker runs
        return {"return_mean": 1.0}, "fake"

    monkeypatch.setattr(worker, "_evaluate", moving)
    outcomes = run_worker(alias="champion", echo=lambda line: None)
    assert [(o.ref.version, o.state) for o in outcomes] == [("1", "evaluated")]

    monkeypatch.setattr(worker, "_evaluate", lambda *a: ({"return_mean": 5.0}, "fake"))
    outcomes = run_worker(all_versions=True, promote_best="champion", echo=lambda line: None)
    assert [(o.ref.version, o.state) for o in outcomes] == [("1", "done"), ("2", "evaluated")]
    assert tracking.get_alias(MODEL, "champion") == "2"
    run_worker(all_versions=True, promote_best="champion", metric="-return_mean", echo=print)
    assert tracking.get_alias(MODEL, "champion") == "1"


def test_an_alias_no_model_has_is_one_line_not_silence(registered):
    with pytest.raises(TrackingError, match="no registered d2t2 model has an alias 'nope'"):
        run_worker(alias="nope", echo=lambda line: None)


# --- many workers against a real server -------------------------------------------------------

STRESS_WORKER = """
import pathlib, random, sys, time
import d2t2.worker as w
from d2t2 import tracking

def fake_evaluate(bundle, settings, out_dir, progress):
    time.sleep(random.uniform(0.0, 0.2))  # widens the window between claim and result
    (out_dir / "episodes.json").write_text("[]")
    return {"return_mean": 1.0, "return_se": 0.0}, "fake-engine"

w._evaluate = fake_evaluate
tracking.fetch_model = lambda uri, destination: destination  # the claim is under test, not files
gate, me, rounds, models = pathlib.Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4:]
(gate.parent / f"ready-{me}").touch()
while not gate.exists():
    time.sleep(0.01)
for _ in range(rounds):
    for episodes in (2, 3):
        for model in models:
            w.run_worker(model=model, all_versions=True, episodes=episodes, echo=lambda line: None)
"""


def _stress_registry(uri: str, names: list[str], versions: int) -> None:
    """d2t2-managed models of ``versions`` versions each, all on one tiny folder (the workers
    under test never read the files)."""
    c = MlflowClient(uri, uri)
    experiment = c.create_experiment(f"source-of-{names[0]}")
    run = c.create_run(experiment)
    c.log_text(run.info.run_id, "{}", "model/MLmodel")
    source = f"{run.info.artifact_uri}/model"
    for name in names:
        c.create_registered_model(name, tags={tracking.MANAGED: "true"})
        for _ in range(versions):
            c.create_model_version(name, source, run.info.run_id, await_creation_for=0)


@on_the_server
@pytest.mark.slow
def test_concurrent_workers_on_a_server_evaluate_each_pair_exactly_once(
    tmp_path, mlflow_server, monkeypatch
):
    """Issue 14 item 2: several worker processes started together against one `mlflow server`,
    two rounds over several versions and two evaluation settings: exactly one evaluation run per
    (version, settings), FINISHED, named by the version's tags, and none marked abandoned."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server.url)
    _race(mlflow_server.url, tmp_path, names=["stress-a", "stress-b"], versions=3, workers=4)


@on_postgres
@pytest.mark.slow
def test_concurrent_workers_on_postgres_evaluate_each_pair_exactly_once(
    tmp_path, postgres_mlflow_server, monkeypatch
):
    """Issue 32 item 6: the same race on the stack docs/deploy.md runs, `mlflow server` on
    PostgreSQL, over 10 versions (2 models x 5) and two settings."""
    monkeypatch.setenv("MLFLOW_TRACKING_URI", postgres_mlflow_server.url)
    _race(postgres_mlflow_server.url, tmp_path, names=["pg-a", "pg-b"], versions=5, workers=4)


def _race(url: str, tmp_path, names: list[str], versions: int, workers: int, rounds: int = 2):
    _stress_registry(url, names, versions)
    gate = tmp_path / "go"
    processes = [
        subprocess.Popen(
            [sys.executable, "-c", STRESS_WORKER, str(gate), str(i), str(rounds), *names],
            env=dict(os.environ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(workers)
    ]
    try:
        while len(list(tmp_path.glob("ready-*"))) < workers:
            assert all(p.poll() is None for p in processes), "a worker exited early"
            time.sleep(0.1)
        gate.touch()  # all at once: they reach the same versions at the same moments
        outputs = [p.communicate(timeout=600)[0] for p in processes]
    finally:
        for p in processes:
            p.kill()
    failed = [out[-3000:] for p, out in zip(processes, outputs, strict=True) if p.returncode]
    assert not failed, "\n".join(failed)
    c = MlflowClient(url, url)
    experiment = c.get_experiment_by_name(tracking.EVALUATION_EXPERIMENT).experiment_id
    runs = [  # every run of these models, whatever its state (deleted ones aside)
        r
        for name in names
        for r in c.search_runs([experiment], f"tags.`d2t2.model` = '{name}'", max_results=5000)
    ]
    per_pair: dict[tuple[str, str, str], list] = {}
    for r in runs:
        tags = r.data.tags
        assert "abandoned" not in tags.get(tracking.ERROR, ""), tags
        pair = (tags["d2t2.model"], tags["d2t2.version_of"], tags["d2t2.eval_hash"])
        per_pair.setdefault(pair, []).append(r)
    assert len(per_pair) == len(names) * versions * 2
    for (name, version, h), pair_runs in per_pair.items():
        assert [r.info.status for r in pair_runs] == ["FINISHED"], (name, version, h)
        tags = c.get_model_version(name, version).tags
        assert tags[f"d2t2.eval.{h}.status"] == "done"
        assert tags[f"d2t2.eval.{h}.run_id"] == pair_runs[0].info.run_id


@on_the_server
def test_a_claim_is_a_compare_and_set_on_the_server(mlflow_server, monkeypatch):
    """The premise of exactly-once evaluation: of the workers claiming an attempt at once,
    exactly one wins and every other reads the winner back; a claim cannot be changed, and the
    same claim sent again (a retried request) is harmless."""
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server.url)
    _stress_registry(mlflow_server.url, ["claim-premise"], 1)
    ref = tracking.VersionRef("claim-premise", "1")
    first = tracking.claim(ref, "h", 1, "run-a")
    assert tracking.claim(ref, "h", 1, "run-b", worker="elsewhere:1") == first
    assert tracking.claim(ref, "h", 1, "run-a", claimed=first.claimed) == first
    with ThreadPoolExecutor(8) as pool:
        held = list(pool.map(lambda i: tracking.claim(ref, "h", 2, f"run-{i}"), range(8)))
    assert len({c.run_id for c in held}) == 1
    assert [(c.attempt, c.run_id) for c in tracking.claims(ref, "h")] == [
        (1, "run-a"),
        (2, held[0].run_id),
    ]


def test_actor_settings_name_their_own_results_and_leave_the_old_hash_alone():
    from d2t2.home import config_hash
    from d2t2.worker import resolve_settings

    plain = resolve_settings({}, {"episodes": 5})
    # the hash of a result from before the worker took actor settings
    assert plain.hash == config_hash("d2t2-evaluation", dict(episodes=5, num_envs=10, seed=10_000))
    steered = resolve_settings({}, {"episodes": 5, "actor": {"q_margin": 0.5}})
    assert steered.hash != plain.hash and steered.record()["actor"] == (("q_margin", 0.5),)
    assert "actor" not in plain.record()
