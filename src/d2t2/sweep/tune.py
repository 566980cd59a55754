"""Running a sweep on Ray Tune: the search space, one trial per point and seed, the scheduler.

Each trial is one :func:`d2t2.pipeline.run_pipeline` with the point's overrides, evaluated by
the pipeline. Stages the swept keys do not touch have the same cache key in every trial, so they
are trained once (under a file lock: a concurrent trial waits for it) and reused. Each trial's
pipeline run becomes a child of the sweep's MLflow run. A sweep interrupted (Ctrl-C, killed
driver) continues with ``--resume`` (``Tuner.restore``): finished trials are kept, unfinished
ones rerun (their finished stages come from the stage cache). A trial that raises is retried
``max_failures`` times, then reported with its error while the others go on.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2t2.errors import ConfigError, D2T2Error
from d2t2.home import atomic_write_json, d2t2_home, inside
from d2t2.sweep.report import best_point, write_results
from d2t2.sweep.spec import SweepSpec


def param_space(spec: SweepSpec) -> dict[str, Any]:
    from ray import tune

    if spec.design == "one-factor":
        params: Any = tune.grid_search(spec.points())
    else:
        params = {}
        for dim in spec.space:
            if dim.kind == "grid":
                params[dim.key] = tune.grid_search(list(dim.values))
            elif dim.kind == "choice":
                params[dim.key] = tune.choice(list(dim.values))
            elif dim.kind == "uniform":
                params[dim.key] = tune.uniform(dim.low, dim.high)
            else:
                params[dim.key] = tune.loguniform(dim.low, dim.high)
    # Ray's grid varies the last key fastest: all seeds of a point run back to back, so a
    # partial (interrupted) sweep has whole points.
    return {"params": params, "seed": tune.grid_search(list(spec.seeds))}


def _trial(config: dict[str, Any], context: dict[str, Any]) -> None:
    """One trial: the pipeline at the point's overrides. With ASHA rungs the policy trains once
    to the last rung's budget and reports an evaluation at every rung on the way (docs/sweeps.md),
    so the scheduler can stop it early and a trial never retrains for a larger budget."""
    os.environ.update(context["env"])
    os.chdir(context["cwd"])
    import ray
    import torch
    from ray import tune

    from d2t2 import tracking
    from d2t2.pipeline import run_pipeline

    torch.set_num_threads(1)
    trial_id = tune.get_context().get_trial_id() or "local"
    # Ray's own hostname and node_ip do not tell apart two nodes of one machine.
    node_id = ray.get_runtime_context().get_node_id()
    point = dict(config["params"])
    seed = int(config["seed"])
    rungs = list(context["rungs"])
    pairs = {**context["fixed"], **point, "seed": seed}
    if rungs:
        pairs["stages.policy.trainer.max_steps"] = rungs[-1]
    shown = {**point, "seed": seed}

    def report_rung(step: int, metrics: dict[str, float]) -> None:
        tune.report(
            {**metrics, "rung": rungs.index(step), "policy_steps": step, "node_id": node_id}
        )

    try:
        result = run_pipeline(
            context["experiment"],
            pairs,
            smoke=context["smoke"],
            progress=False,
            evaluate=True,
            register=context["register"],
            rungs=rungs,
            report=report_rung,
        )
        run_id = result.tracking.run_id if result.tracking else None
        if run_id:
            tracking.adopt_trial_run(
                context["parent_run_id"], run_id, context["name"], trial_id, shown
            )
        report = {k: float(v) for k, v in result.evaluation.metrics.items()}
        report["rung"] = max(len(rungs) - 1, 0)
        report["stages_cached"] = sum(1 for s in result.stages.values() if s.cached)
        report["node_id"] = node_id
        if rungs:
            report["policy_steps"] = rungs[-1]
        tune.report(report)
    except Exception as err:
        message = f"{type(err).__name__}: {err}".strip().splitlines()[0]
        # If the tracking server is what failed, Ray still records the error.
        with contextlib.suppress(D2T2Error):
            tracking.log_failed_trial(
                context["parent_run_id"],
                context["name"],
                trial_id,
                shown,
                f"{message}\n{traceback.format_exc()}",
            )
        raise


def _trial_dirname(trial) -> str:
    return f"trial_{trial.trial_id}"


@dataclass
class SweepOutcome:
    spec: SweepSpec
    rows: list[dict[str, Any]]
    markdown: str
    files: dict[str, Path]
    parent_run_id: str
    elapsed_s: float
    interrupted: bool = False

    @property
    def errors(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] == "ERROR"]


def sweep_dir(spec: SweepSpec) -> Path:
    return inside(d2t2_home(), "sweeps", spec.name)


def ray_dir(spec: SweepSpec) -> Path:
    return inside(d2t2_home(), "ray_results", spec.name)


def run_sweep(
    spec: SweepSpec,
    *,
    address: str | None = None,
    resume: bool = False,
    fresh: bool = False,
    max_concurrent: int | None = None,
    echo: Callable[[str], None] = print,
) -> SweepOutcome:
    """Run (or ``resume``) the sweep on a local Ray (or the cluster at ``address``)."""
    from d2t2 import tracking

    started = time.monotonic()
    experiment_dir = ray_dir(spec)
    state_file = sweep_dir(spec) / "state.json"
    state = _previous_state(spec, experiment_dir, state_file, resume, fresh)
    tracking.check_reachable()  # before Ray and before any trial
    if resume:
        parent_run_id = state["parent_run_id"]
        tracking.reopen_run(parent_run_id)
        elapsed_before = float(state.get("elapsed_s", 0.0))
    else:
        parent_run_id = tracking.start_sweep_run(spec.name, _sweep_settings(spec), spec.text)
        elapsed_before = 0.0
        state = {"parent_run_id": parent_run_id, "digest": spec.digest, "path": str(spec.path)}
        atomic_write_json(state_file, state)

    rows, interrupted = _run_trials(
        spec, experiment_dir, parent_run_id, resume, address, max_concurrent, echo
    )
    elapsed = elapsed_before + time.monotonic() - started
    state["elapsed_s"] = elapsed
    atomic_write_json(state_file, state)
    markdown, files = write_results(spec, rows, sweep_dir(spec), elapsed)
    tracking.finish_sweep_run(
        parent_run_id,
        _sweep_summary(spec, rows, elapsed),
        list(files.values()),
        "KILLED" if interrupted else "FINISHED",
    )
    return SweepOutcome(spec, rows, markdown, files, parent_run_id, elapsed, interrupted)


def _previous_state(
    spec: SweepSpec, experiment_dir: Path, state_file: Path, resume: bool, fresh: bool
) -> dict[str, Any] | None:
    """The state a ``resume`` continues, refused if missing or for another sweep file; else
    None, after ``fresh`` clears an earlier run (a sweep that already ran needs one of them)."""
    if resume and fresh:
        raise ConfigError("--resume continues a sweep and --fresh starts it over: pick one")
    if resume:
        if not state_file.is_file() or not (experiment_dir / "tuner.pkl").is_file():
            raise ConfigError(f"sweep {spec.name!r} has nothing to resume at {experiment_dir}")
        state = json.loads(state_file.read_text())
        if state.get("digest") != spec.digest:
            raise ConfigError(
                f"{spec.path} changed since sweep {spec.name!r} started; rerun it with --fresh"
            )
        return state
    if experiment_dir.exists() or state_file.exists():
        if not fresh:
            raise ConfigError(
                f"sweep {spec.name!r} already ran (results in {experiment_dir}); pass --resume to "
                "continue it or --fresh to start over (finished stages stay cached)"
            )
        shutil.rmtree(experiment_dir, ignore_errors=True)
        shutil.rmtree(sweep_dir(spec), ignore_errors=True)
    return None


def _sweep_settings(spec: SweepSpec) -> dict[str, Any]:
    """What the sweep's parent MLflow run records as its parameters."""
    return {
        "experiment": spec.experiment,
        "design": spec.design,
        "seeds": list(spec.seeds),
        "metric": spec.metric,
        "mode": spec.mode,
        "smoke": spec.smoke,
        "space": {d.key: list(d.values) or [d.kind, d.low, d.high] for d in spec.space},
        **{f"fixed.{k}": v for k, v in spec.fixed.items()},
    }


def _run_trials(
    spec: SweepSpec,
    experiment_dir: Path,
    parent_run_id: str,
    resume: bool,
    address: str | None,
    max_concurrent: int | None,
    echo: Callable[[str], None],
) -> tuple[list[dict[str, Any]], bool]:
    """Every trial's row, and whether the sweep stopped before all of them finished. Whatever
    interrupts Tune closes the parent run as KILLED before it propagates."""
    from d2t2 import tracking

    owns_ray = _start_ray(address)
    try:
        grid = _fit(spec, experiment_dir, parent_run_id, resume, max_concurrent, echo)
        rows = _rows(spec, grid)
        # Trials Tune had not created yet are missing from the rows altogether.
        interrupted = len(rows) < spec.trial_count() or any(
            r["status"] in ("PENDING", "RUNNING", "PAUSED") for r in rows
        )
    except BaseException as err:
        tracking.finish_sweep_run(parent_run_id, {}, [], "KILLED", f"{type(err).__name__}: {err}")
        raise
    finally:
        if owns_ray:
            import ray

            ray.shutdown()
    return rows, interrupted


def _sweep_summary(spec: SweepSpec, rows: list[dict[str, Any]], elapsed: float) -> dict:
    """The parent run's final metrics: trial counts, elapsed time and the best point's score."""
    finished = [r for r in rows if r["status"] == "TERMINATED"]
    summary = {"trials": float(len(rows)), "trials_finished": float(len(finished))}
    summary["trials_failed"] = float(sum(r["status"] == "ERROR" for r in rows))
    summary["elapsed_s"] = elapsed
    best = best_point(spec, rows)
    if best is not None:
        summary[f"best_{spec.metric}"] = best[1]
    return summary


def _start_ray(address: str | None) -> bool:
    """Connect to ``address``, or start a local Ray; False when one is already initialised."""
    import ray

    os.environ.setdefault("RAY_DEDUP_LOGS", "1")
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "1")
    if ray.is_initialized():
        return False
    if address:
        try:
            ray.init(address=address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ConfigError(f"cannot connect to the Ray cluster at {address}: {first}") from None
        return True
    cpus = int(os.environ.get("D2T2_RAY_NUM_CPUS") or os.cpu_count() or 2)
    # "local": a new Ray of our own, even where a bare ray.init() would join a cluster that
    # `ray start` left on this machine (and refuse num_cpus there, with a traceback).
    ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    return True


def _fit(spec, experiment_dir: Path, parent_run_id: str, resume: bool, max_concurrent, echo):
    from ray import tune

    from d2t2.config import config_root
    from d2t2.tracking import tracking_uri

    uri = tracking_uri()
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        uri = "sqlite:///" + str(Path(uri.removeprefix("sqlite:///")).resolve())
    env = {
        "D2T2_HOME": str(d2t2_home()),
        "MLFLOW_TRACKING_URI": uri,
        "D2T2_CONF": str(config_root()),
    }
    for name in ("MINARI_DATASETS_PATH", "D2T2_OFFLINE", "HF_HUB_OFFLINE"):
        if os.environ.get(name):
            value = os.environ[name]
            env[name] = str(Path(value).resolve()) if name == "MINARI_DATASETS_PATH" else value
    context = {
        "env": env,
        "cwd": str(Path.cwd()),
        "experiment": spec.experiment,
        "fixed": dict(spec.fixed),
        "smoke": spec.smoke,
        "register": spec.register,
        "rungs": spec.rungs,
        "name": spec.name,
        "parent_run_id": parent_run_id,
    }
    resources = {"CPU": spec.resources.get("cpu", 1.0)}
    if spec.resources.get("gpu"):
        resources["GPU"] = spec.resources["gpu"]
    trainable = tune.with_resources(tune.with_parameters(_trial, context=context), resources)
    count = spec.trial_count()
    echo(f"sweep {spec.name}: {spec.experiment}, {count} trials, results under {experiment_dir}")
    if resume:
        tuner = tune.Tuner.restore(
            str(experiment_dir), trainable, resume_unfinished=True, resume_errored=True
        )
    else:
        scheduler = None
        if spec.scheduler:
            from ray.tune.schedulers import ASHAScheduler

            scheduler = ASHAScheduler(
                time_attr="training_iteration",
                max_t=len(spec.rungs),  # training_iteration counts the rung reports
                grace_period=spec.scheduler["grace_period"],
                reduction_factor=spec.scheduler["reduction_factor"],
            )
        tuner = tune.Tuner(
            trainable,
            param_space=param_space(spec),
            tune_config=tune.TuneConfig(
                metric=spec.metric,
                mode=spec.mode,
                scheduler=scheduler,
                num_samples=spec.num_samples,
                max_concurrent_trials=max_concurrent or spec.max_concurrent,
                reuse_actors=True,
                trial_dirname_creator=_trial_dirname,
            ),
            run_config=tune.RunConfig(
                name=spec.name,
                storage_path=str(experiment_dir.parent),
                failure_config=tune.FailureConfig(max_failures=spec.max_failures),
                verbose=1,
            ),
        )
    return tuner.fit()


#: Ray's own entries of a trial's result, left out of trials.csv.
RAY_BOOKKEEPING = {
    "pid",
    "timestamp",
    "time_since_restore",
    "time_this_iter_s",
    "iterations_since_restore",
    "training_iteration",
    "done",
}


def _rows(spec: SweepSpec, grid) -> list[dict[str, Any]]:
    """One row per trial: status, seed, swept values, error and last reported metrics."""
    analysis = getattr(grid, "_experiment_analysis", None)
    trials = {t.trial_id: t for t in getattr(analysis, "trials", [])}
    rows = []
    for result in grid:
        config = result.config or {}
        metrics = dict(result.metrics or {})
        trial_id = metrics.get("trial_id") or Path(result.path).name.removeprefix("trial_")
        trial = trials.get(trial_id)
        status = trial.status if trial is not None else ("ERROR" if result.error else "TERMINATED")
        error = None
        if result.error is not None:
            error = str(result.error).strip().splitlines() or [type(result.error).__name__]
            error = _root_cause(str(result.error)) or error[0]
        row = {
            "trial_id": trial_id,
            "status": status,
            "seed": config.get("seed"),
            **{k: (config.get("params") or {}).get(k) for k in spec.keys},
            "error": error,
            "node": metrics.get("node_id"),  # the node that finished it (a retry's, if retried)
        }
        last_rung = max(len(spec.rungs) - 1, 0)
        complete = status == "TERMINATED" and metrics.get("rung", 0) == last_rung
        row["complete"] = complete
        for key, value in metrics.items():
            if key in RAY_BOOKKEEPING:
                continue
            if isinstance(value, int | float) and not isinstance(value, bool):
                row[f"m.{key}"] = float(value)
        rows.append(row)
    return sorted(rows, key=lambda r: r["trial_id"])


def _root_cause(text: str) -> str | None:
    """The last ``SomeError: message`` line of a Ray error's traceback text."""
    lines = [
        ln.strip() for ln in text.splitlines() if re.match(r"^\s*[\w.]+(Error|Exception): ", ln)
    ]
    return lines[-1] if lines else None
