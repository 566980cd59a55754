"""Evaluation runs (experiment ``d2t2-evaluation``, see :mod:`d2t2.worker`) and the claims that
let exactly one worker evaluate a (version, evaluation settings) pair.

A claim is a **param** of the version's source run (the pipeline run that registered it):
``d2t2.claim.<model>.v<version>.<h>.<n>`` = the claimant's evaluation run, worker and time, for
attempt ``n`` under settings hash ``h``. MLflow params are immutable: the store inserts a param under the
primary key (run, key), and logging an existing key with another value fails with
``INVALID_PARAMETER_VALUE`` (the same value again succeeds, so a retried request is harmless).
That is a compare-and-set the database decides, on an ``mlflow server`` as on a local sqlite
store: of the workers that claim attempt ``n`` at once exactly one wins, and the others read
the winner back and withdraw. A claim is never changed; a new attempt (``n + 1``) replaces a
claim whose claimant died.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2t2.errors import ModelError
from d2t2.home import config_hash
from d2t2.tracking.registry import VersionRef, model_id, upsert
from d2t2.tracking.runs import log_params
from d2t2.tracking.session import (
    ERROR,
    EVAL_HASH,
    EVALUATION_EXPERIMENT,
    KIND,
    MODEL,
    VERSION,
    pid_namespace,
    process_gone,
    session,
    start_run,
)

# mlflow is imported inside the functions: importing d2t2.tracking stays cheap.


@dataclass(frozen=True)
class EvaluationRun:
    run_id: str
    status: str  # RUNNING | FINISHED | FAILED | KILLED | SCHEDULED
    start_time: int
    metrics: dict[str, float]
    tags: dict[str, str]


def evaluation_runs(ref: VersionRef, eval_hash: str) -> list[EvaluationRun]:
    """The (non-deleted) evaluation runs of a version under one evaluation config, oldest first."""
    s = session()
    experiment_id = s.known_experiment_id(EVALUATION_EXPERIMENT)
    if experiment_id is None:
        return []
    with s.call(f"searching the evaluation runs of {ref}") as client:
        runs = client.search_runs(
            [experiment_id],
            filter_string=(
                f"tags.`{MODEL}` = '{ref.name}' and tags.`{VERSION}` = '{ref.version}' "
                f"and tags.`{EVAL_HASH}` = '{eval_hash}'"
            ),
            order_by=["attributes.start_time ASC"],
        )
    return [
        EvaluationRun(
            r.info.run_id, r.info.status, r.info.start_time, dict(r.data.metrics), dict(r.data.tags)
        )
        for r in runs
    ]


def evaluation_run(run_id: str) -> EvaluationRun | None:
    """One evaluation run by id; None once it is deleted (or never existed)."""
    from mlflow.exceptions import MlflowException

    with session().call(f"reading run {run_id}") as client:
        try:
            r = client.get_run(run_id)
        except MlflowException as err:
            if err.error_code == "RESOURCE_DOES_NOT_EXIST":
                return None
            raise
    if r.info.lifecycle_stage == "deleted":
        return None
    return EvaluationRun(
        r.info.run_id, r.info.status, r.info.start_time, dict(r.data.metrics), dict(r.data.tags)
    )


def start_evaluation_run(
    ref: VersionRef, eval_hash: str, settings: Mapping[str, Any], tags: Mapping[str, str]
) -> str:
    s = session()
    experiment_id = s.experiment_id(EVALUATION_EXPERIMENT)
    with s.call(f"starting the evaluation run of {ref}") as client:
        run_tags = {KIND: "evaluation", MODEL: ref.name, VERSION: ref.version, EVAL_HASH: eval_hash}
        run = start_run(
            client, experiment_id, f"eval-{ref.name}-v{ref.version}", {**run_tags, **tags}
        )
        log_params(client, run.info.run_id, settings)
    return run.info.run_id


def finish_evaluation_run(
    run_id: str,
    ref: VersionRef,
    metrics: Mapping[str, float],
    results_dir: Path,
    tags: Mapping[str, str],
) -> None:
    """Log the metrics (linked to the version's logged model) and the result files, then mark
    the run FINISHED: a FINISHED evaluation run is always complete."""
    from mlflow.entities import Metric, RunTag

    with session().call(f"logging the evaluation of {ref}") as client:
        logged = model_id(client.get_model_version(ref.name, ref.version))
        now = int(time.time() * 1000)
        entries = [Metric(k, float(v), now, 0, model_id=logged) for k, v in metrics.items()]
        client.log_batch(run_id, metrics=entries, tags=[RunTag(k, str(v)) for k, v in tags.items()])
        client.log_artifacts(run_id, str(results_dir), "results")
        client.set_terminated(run_id, "FINISHED")


def end_run(run_id: str, status: str, reason: str | None = None) -> None:
    with session().call(f"ending run {run_id}") as client:
        if reason:
            upsert(client.set_tag, run_id, ERROR, reason[:5000])
        client.set_terminated(run_id, status)


def delete_run(run_id: str) -> None:
    with session().call(f"deleting run {run_id}") as client:
        client.delete_run(run_id)


# --- claims --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """Attempt ``attempt`` at evaluating a (version, settings) pair, held by one run."""

    attempt: int
    run_id: str
    worker: str  # host:pid
    pid_namespace: str
    claimed: float  # unix time

    def gone(self, max_age_s: float) -> str | None:
        """Why the claimant cannot still be at work (None: it may be). A claim of this very
        process counts as given up: a worker evaluates one pair at a time."""
        host, _, pid = self.worker.rpartition(":")
        return process_gone(
            host, pid, self.pid_namespace, self.claimed, max_age_s, mine_alive=False
        )


def claim_prefix(ref: VersionRef, eval_hash: str) -> str:
    """The claim keys of one (version, settings) pair, less the attempt number. They name the
    version too: one run may be the source of several versions."""
    name = ref.name
    if not re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,120}", name):  # what a param key allows
        name = config_hash(name)
    return f"d2t2.claim.{name}.v{ref.version}.{eval_hash}."


def claims(ref: VersionRef, eval_hash: str) -> list[Claim]:
    """The claims made so far on (``ref``, ``eval_hash``), in attempt order."""
    prefix = claim_prefix(ref, eval_hash)
    with session().call(f"reading the claims on {ref}") as client:
        params = client.get_run(_source_run(client, ref)).data.params
    found = [
        _parse(k, v)
        for k, v in params.items()
        if k.startswith(prefix) and k[len(prefix) :].isdigit()
    ]
    return sorted((c for c in found if c is not None), key=lambda c: c.attempt)


def claim(
    ref: VersionRef,
    eval_hash: str,
    attempt: int,
    run_id: str,
    *,
    worker: str | None = None,
    claimed: float | None = None,
) -> Claim:
    """Claim attempt ``attempt`` on (``ref``, ``eval_hash``) for evaluation run ``run_id``: the
    claim that holds afterwards, ours or the one another worker made first."""
    from mlflow.exceptions import MlflowException

    key = claim_prefix(ref, eval_hash) + str(attempt)
    value = json.dumps(
        {
            "run_id": run_id,
            "worker": worker or f"{socket.gethostname()}:{os.getpid()}",
            "pid_namespace": pid_namespace() if worker is None else "",
            "claimed": round(time.time() if claimed is None else claimed, 3),
        },
        sort_keys=True,
    )
    with session().call(f"claiming {ref} for evaluation") as client:
        source = _source_run(client, ref)
        try:
            client.log_param(source, key, value)
        except MlflowException as err:
            if err.error_code != "INVALID_PARAMETER_VALUE":
                raise
            existing = client.get_run(source).data.params.get(key)
            if existing is None:  # refused for another reason (the source run was deleted)
                first = (str(err.message).strip().splitlines() or ["refused"])[0]
                raise ModelError(f"{ref}: cannot claim it on its source run ({first})") from None
            value = existing
    held = _parse(key, value)
    if held is None:
        raise ModelError(f"{ref}: its claim {key} is not readable ({value[:200]})")
    return held


#: (tracking URI, model, version) -> the version's source run, which MLflow never changes.
_SOURCE_RUNS: dict[tuple[str, str, str], str] = {}


def _source_run(client, ref: VersionRef) -> str:
    key = (session().uri, ref.name, ref.version)
    if key in _SOURCE_RUNS:
        return _SOURCE_RUNS[key]
    run_id = client.get_model_version(ref.name, ref.version).run_id
    if not run_id:
        raise ModelError(
            f"{ref}: it has no source run, which is where workers claim a version; register "
            "versions from a run (as `d2t2 run` does)"
        )
    _SOURCE_RUNS[key] = run_id
    return run_id


def _parse(key: str, value: str) -> Claim | None:
    try:
        fields = json.loads(value)
        return Claim(
            int(key.rsplit(".", 1)[1]),
            str(fields["run_id"]),
            str(fields["worker"]),
            str(fields.get("pid_namespace", "")),
            float(fields["claimed"]),
        )
    except (ValueError, KeyError, TypeError, IndexError):
        return None
