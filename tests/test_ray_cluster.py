"""``d2t2 sweep --address`` on a Ray cluster of three nodes on this one machine, made with Ray's
own ``ray.cluster_utils.Cluster`` (a head and two workers of one CPU each, token
authentication as Ray clusters have by default), against the same sweep on one local node.

The smoke sweep (policy depth {1, 2} x seeds {0, 1}) runs from a ``d2t2 sweep`` driver
process as a user runs it. Its first three trials start together, one per node, and the
test holds them at the end of their training: it takes the lock the pipeline holds while it
exports and evaluates a bundle (``bundles/<experiment>/export.lock`` under ``D2T2_HOME``),
waits for the three policies, then kills one worker with Ray's ``Cluster.remove_node`` while
its trial waits on that lock. The sweep finishes on the other two nodes, every trial
reported, no stage trained twice (the retry loads what the killed attempt trained from the
shared home), every trial scoring what it scored on one node.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "sweeps" / "smoke.yaml"
EXPERIMENT = "tailgate-d2t2"
STAGES = ("value", "guidance", "latent", "policy")
#: what a trial reports about itself rather than about its policy
NOT_SCORES = {"m.stages_cached", "m.rung", "m.time_total_s"}

pytestmark = pytest.mark.slow


def _sweep(home: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "D2T2_HOME": str(home)}
    return subprocess.Popen(
        [sys.executable, "-m", "d2t2.cli", "sweep", str(SMOKE), "--json", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def _finish(driver: subprocess.Popen, timeout: float) -> dict:
    """The driver's ``--json`` line, once it has exited 0."""
    try:
        output, _ = driver.communicate(timeout=timeout)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.communicate()
    assert driver.returncode == 0, output[-4000:]
    return json.loads(output.strip().splitlines()[-1])


def _wait_for(condition, driver: subprocess.Popen, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if driver.poll() is not None:
            pytest.fail(f"the sweep ended before {what}: {driver.communicate()[0][-4000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} after {timeout:.0f} s")
        time.sleep(0.1)


def _trials(outcome: dict) -> dict[tuple[int, int], dict[str, str]]:
    """trials.csv, by (policy depth, seed)."""
    with open(outcome["files"]["trials.csv"], newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {(int(r["stages.policy.params.n_layer"]), int(r["seed"])): r for r in rows}


def _scores(row: dict[str, str]) -> dict[str, str]:
    """A trial's evaluation metrics as written (the text compares the floats exactly)."""
    return {k: v for k, v in row.items() if k.startswith("m.") and k not in NOT_SCORES}


def _done(home: Path, stage: str) -> list[Path]:
    return list((home / "stages" / stage).glob("*/done.json"))


def _children(pid: int) -> set[int]:
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                kids.add(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.fixture
def cluster(monkeypatch):
    """A head and two workers, one CPU each. Its own Ray temp folder: a cluster writes its
    address where a bare ``ray.init()`` on this machine would find and join it."""
    from ray.cluster_utils import Cluster

    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Unix socket paths
    monkeypatch.setenv("RAY_TMPDIR", str(temp))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    # the token every node and driver shares, as on a real cluster (docs/deploy.md)
    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    made = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        for _ in range(2):
            made.add_node(num_cpus=1)
        made.wait_for_nodes()
        yield made
    finally:
        made.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def _stage_runs(parent_run_id: str) -> list:
    """Every stage training the sweep's tracking store saw, finished or not."""
    from mlflow.tracking import MlflowClient

    from d2t2 import tracking

    client = MlflowClient()
    experiment_id = client.get_run(parent_run_id).info.experiment_id
    return client.search_runs(
        [experiment_id], filter_string=f"tags.`{tracking.KIND}` = 'stage'", max_results=1000
    )


def test_smoke_sweep_on_three_nodes_survives_a_killed_worker(
    cluster, tmp_path, mlflow_template_db, monkeypatch
):
    from ray._private import ray_constants

    from d2t2 import tracking
    from d2t2.home import file_lock, inside

    # --- the same sweep on one node: a local Ray of its own, although the cluster's address
    # is where a bare ray.init() looks for one
    alone_db = tmp_path / "one-node.db"
    shutil.copyfile(mlflow_template_db, alone_db)
    with monkeypatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{alone_db}")
        mp.setenv("D2T2_RAY_NUM_CPUS", "2")
        alone_home = tmp_path / "one-node"
        alone = _trials(_finish(_sweep(alone_home), timeout=300))
    cluster_nodes = {cluster.head_node.node_id} | {n.node_id for n in cluster.worker_nodes}
    assert len({r["node"] for r in alone.values()}) == 1
    assert not {r["node"] for r in alone.values()} & cluster_nodes

    # --- on the cluster, one worker killed while its trial runs
    survivor, doomed = list(cluster.worker_nodes)
    raylet = doomed.all_processes[ray_constants.PROCESS_TYPE_RAYLET][0].process.pid
    home = tmp_path / "cluster"
    driver = _sweep(home, "--address", cluster.address)
    try:
        with file_lock(inside(home, "bundles", EXPERIMENT, "export")):
            # one CPU per node and per trial: the first three trials run one per node
            _wait_for(lambda: len(_done(home, "policy")) == 3, driver, 240, "three policies")
            assert not list(home.glob("evaluations/*/*/*/metrics.json"))  # all three held
            workers = _children(raylet)
            assert workers
            cluster.remove_node(doomed, allow_graceful=False)
            # Released only once the dead node's trial process is gone: it must not go on to
            # export and log a run after Ray has given its trial to another node.
            _wait_for(lambda: not any(_alive(p) for p in workers), driver, 60, "the workers' end")
        outcome = _finish(driver, timeout=300)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert outcome["trials"] == 4 and not outcome["failed"] and not outcome["interrupted"]
    rows = _trials(outcome)
    assert [r["status"] for r in rows.values()] == ["TERMINATED"] * 4
    # every trial reported, from the two nodes left
    assert {r["node"] for r in rows.values()} == {cluster.head_node.node_id, survivor.node_id}

    children = tracking.child_runs(outcome["parent_run_id"])
    assert sorted(c["tags"][tracking.TRIAL] for c in children) == sorted(
        r["trial_id"] for r in rows.values()
    )  # one pipeline run per trial: the killed attempt left none
    assert all(c["status"] == "FINISHED" for c in children)

    # no stage trained twice: the storage both nodes see holds one entry per stage key (each
    # seed's value, guidance and latent, and one policy per trial), and the tracking store one
    # finished training per key - the killed trial's retry loaded what it had trained
    assert [len(_done(home, stage)) for stage in STAGES] == [2, 2, 2, 4]
    runs = _stage_runs(outcome["parent_run_id"])
    keys = [run.data.tags[tracking.STAGE_KEY] for run in runs]
    assert len(keys) == len(set(keys)) == 10
    assert {run.info.status for run in runs} == {"FINISHED"}

    # The same trials on one node and on the cluster score the same: every stage starts from
    # the run's seed, so which trial of a seed trained the shared stages, and on which node,
    # does not change any weight (issue 32, item 4)
    assert alone.keys() == rows.keys()
    assert all(_scores(row) for row in alone.values())
    assert {k: _scores(r) for k, r in rows.items()} == {k: _scores(r) for k, r in alone.items()}
