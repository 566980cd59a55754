"""Sweep runs (:mod:`d2t2.sweep`): a parent run per sweep in experiment ``d2t2``, each trial's
pipeline run adopted as its child, a FAILED child for a trial attempt that raised."""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from d2t2.tracking.runs import log_params
from d2t2.tracking.session import (
    ERROR,
    KIND,
    PARENT,
    TRAINING_EXPERIMENT,
    process_tags,
    session,
    start_run,
)

SWEEP = "d2t2.sweep"
TRIAL = "d2t2.sweep.trial"


def start_sweep_run(name: str, params: Mapping[str, Any], spec_text: str) -> str:
    """A sweep's parent run (experiment ``d2t2``, RUNNING until :func:`finish_sweep_run`): the
    sweep settings as params and the sweep file as ``sweep.yaml``."""
    s = session()
    experiment_id = s.experiment_id(TRAINING_EXPERIMENT)
    with s.call(f"starting the MLflow run of sweep {name}") as client:
        run = start_run(client, experiment_id, f"sweep-{name}", {KIND: "sweep", SWEEP: name})
        log_params(client, run.info.run_id, params)
        client.log_text(run.info.run_id, spec_text, "sweep.yaml")
    return run.info.run_id


def reopen_run(run_id: str) -> None:
    """Mark a (resumed) sweep's parent run RUNNING again, now held by this process."""
    with session().call(f"reopening run {run_id}") as client:
        if ERROR in client.get_run(run_id).data.tags:  # e.g. marked abandoned after a kill
            client.delete_tag(run_id, ERROR)
        for key, value in process_tags().items():
            client.set_tag(run_id, key, value)
        client.update_run(run_id, status="RUNNING")


def adopt_trial_run(
    parent_run_id: str, run_id: str, sweep: str, trial_id: str, point: Mapping[str, Any]
) -> None:
    """Make a trial's pipeline run a child of the sweep's run, tagged with its swept values."""
    with session().call(f"tagging the trial run {run_id}") as client:
        client.set_tag(run_id, PARENT, parent_run_id)
        client.set_tag(run_id, SWEEP, sweep)
        client.set_tag(run_id, TRIAL, trial_id)
        client.set_tag(run_id, "d2t2.sweep.point", json.dumps(dict(point), sort_keys=True))


def log_failed_trial(
    parent_run_id: str, sweep: str, trial_id: str, point: Mapping[str, Any], error: str
) -> str:
    """A FAILED child run of the sweep for a trial attempt that raised, with its error."""
    s = session()
    experiment_id = s.experiment_id(TRAINING_EXPERIMENT)
    with s.call(f"logging the failed trial {trial_id}") as client:
        tags = {
            KIND: "trial",
            PARENT: parent_run_id,
            SWEEP: sweep,
            TRIAL: trial_id,
            "d2t2.sweep.point": json.dumps(dict(point), sort_keys=True),
            ERROR: error[:5000],
        }
        run = start_run(client, experiment_id, f"trial-{trial_id}", tags)
        client.set_terminated(run.info.run_id, "FAILED")
    return run.info.run_id


def finish_sweep_run(
    run_id: str,
    metrics: Mapping[str, float],
    files: list[Path],
    status: str = "FINISHED",
    error: str | None = None,
) -> None:
    """Log the sweep's summary metrics and result files (under ``results/``), then end it."""
    from mlflow.entities import Metric  # mlflow on use: importing d2t2.tracking stays cheap

    with session().call(f"finishing the sweep run {run_id}") as client:
        now = int(time.time() * 1000)
        entries = [Metric(k, float(v), now, 0) for k, v in metrics.items()]
        if entries:
            client.log_batch(run_id, metrics=entries)
        for path in files:
            client.log_artifact(run_id, str(path), "results")
        if error:
            client.set_tag(run_id, ERROR, error[:5000])
        client.set_terminated(run_id, status)


def child_runs(parent_run_id: str) -> list[dict[str, Any]]:
    """The runs whose parent is ``parent_run_id``: id, status, tags and metrics of each."""
    with session().call(f"listing the children of run {parent_run_id}") as client:
        experiment_id = client.get_run(parent_run_id).info.experiment_id
        runs = client.search_runs(
            [experiment_id], filter_string=f"tags.`{PARENT}` = '{parent_run_id}'", max_results=5000
        )
    return [
        {
            "run_id": r.info.run_id,
            "status": r.info.status,
            "tags": dict(r.data.tags),
            "metrics": dict(r.data.metrics),
        }
        for r in runs
    ]
