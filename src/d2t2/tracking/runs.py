"""Training runs: a run per stage fit (and per ``d2t2 fit``), a run per pipeline that adopts the
stage runs as children and registers the bundle (see docs/tracking.md).

Stage runs are created before the pipeline run (the pipeline only knows what it trained at its
end) and adopted as its children there: a stage reused from the cache by a later pipeline keeps
its first parent, one whose pipeline crashed is adopted by the next pipeline that reuses it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2t2.errors import TrackingError
from d2t2.tracking.registry import RegisteredVersion, register_bundle
from d2t2.tracking.session import (
    BUNDLE,
    EXPERIMENT,
    FIT_EXPERIMENT,
    KIND,
    PARENT,
    STAGE,
    STAGE_KEY,
    TRAINING_EXPERIMENT,
    Session,
    session,
    start_run,
)

# mlflow, lightning, matplotlib and yaml are imported inside the functions that use them:
# importing d2t2.tracking stays cheap.

#: The MLflow API's limits: 100 params per batch, 6000 characters per param value.
PARAMS_PER_BATCH = 100
MAX_PARAM_LENGTH = 6000


# --- stage fits ----------------------------------------------------------------------------------


def stage_logger(stage_name: str, trainer_cfg: Mapping[str, Any], directory: Path):
    """Lightning's ``MLFlowLogger`` for one stage fit, on the tracking URI, in a new run tagged
    with the stage's cache key (the folder name) that :func:`log_pipeline` adopts as a child.
    The stage config is logged as params and as ``config/stage.yaml``."""
    import yaml

    s = session()
    experiment_id = s.experiment_id(TRAINING_EXPERIMENT)
    with s.call(f"starting the MLflow run of stage {stage_name}") as client:
        tags = {KIND: "stage", STAGE: stage_name, STAGE_KEY: directory.name}
        run_id = start_run(client, experiment_id, f"stage-{stage_name}", tags).info.run_id
        log_params(client, run_id, {f"trainer.{k}": v for k, v in trainer_cfg.items()})
        params_file = directory / "params.json"
        params = json.loads(params_file.read_text()) if params_file.is_file() else {}
        stage_yaml = {"stage": stage_name, "key": directory.name, "params": params}
        stage_yaml["trainer"] = dict(trainer_cfg)
        client.log_text(run_id, yaml.safe_dump(stage_yaml, sort_keys=False), "config/stage.yaml")
    return _stage_logger_class()(s, run_id, f"stage {stage_name}")


def fit_logger(model_name: str, config_yaml: str):
    """The MLflow logger of a ``d2t2 fit`` (LightningCLI) run: experiment ``d2t2-fit`` on the
    tracking URI, with the resolved LightningCLI config logged as ``config/fit.yaml``."""
    s = session()
    experiment_id = s.experiment_id(FIT_EXPERIMENT)
    with s.call(f"starting the MLflow run of `d2t2 fit` ({model_name})") as client:
        tags = {KIND: "fit", STAGE: model_name}
        run_id = start_run(client, experiment_id, f"fit-{model_name}", tags).info.run_id
        client.log_text(run_id, config_yaml, "config/fit.yaml")
    return _stage_logger_class()(s, run_id, f"`d2t2 fit` {model_name}")


@functools.cache
def _stage_logger_class():
    # Defined on first use: importing Lightning costs seconds that `d2t2 models` should not pay.
    from lightning.pytorch.loggers import MLFlowLogger

    class StageLogger(MLFlowLogger):
        """Lightning's MLflow logger whose failures are one :class:`TrackingError` line (a
        server gone mid-fit stops the fit within MLflow's bounded retries). No plot of its own:
        MLflow charts a stage run's metric histories, and the pipeline run's
        ``plots/training.png`` draws every stage's losses (a figure per stage cost a smoke run
        more than its training; docs/benchmarks.md, "Per-run overhead")."""

        def __init__(self, tracking_session: Session, run_id: str, what: str) -> None:
            super().__init__(tracking_uri=tracking_session.uri, run_id=run_id)
            self._session = tracking_session
            self._what = what

        @property
        def experiment(self):
            with self._session.call(f"opening the MLflow run of {self._what}"):
                return super().experiment

        def log_hyperparams(self, params: Any) -> None:
            with self._session.call(f"logging the hyperparameters of {self._what}"):
                super().log_hyperparams(params)

        def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
            with self._session.call(f"logging the metrics of {self._what}"):
                super().log_metrics(metrics, step)

        def finalize(self, status: str = "success") -> None:
            s = self._session
            if status != "success":
                # Best effort while another error propagates: it, not this, is the news.
                if s.down:
                    return
                try:
                    with s.call(f"ending the MLflow run of {self._what}"):
                        super().finalize(status)
                except TrackingError:
                    pass
                return
            with s.call(f"ending the MLflow run of {self._what}"):
                super().finalize(status)

    return StageLogger


def _log_curves(client, run_id: str, sources: Mapping[str, str], artifact: str, only=None) -> None:
    """One panel per ``sources`` run (label -> run id), a line per metric history, into
    ``run_id``. Per-step and per-epoch copies of a metric are both drawn (``*_step`` / ``*_epoch``)."""
    from matplotlib.figure import Figure

    panels = []
    for label, source in sources.items():
        lines = []
        for key in sorted(client.get_run(source).data.metrics):
            if key == "epoch" or (only is not None and not only(key)):
                continue
            history = client.get_metric_history(source, key)
            if history:
                lines.append((key, sorted((m.step, m.value) for m in history)))
        if lines:
            panels.append((label, lines))
    if not panels:
        return
    cols = min(2, len(panels))
    rows = -(-len(panels) // cols)
    # A fixed layout and one panel per stage: matplotlib's constrained layout and per-panel
    # text cost a smoke run more than its training (benchmarks/smoke_time.py).
    figure = Figure(figsize=(6 * cols, 3.2 * rows))
    inch = 1 / (3.2 * rows)  # of the figure's height: margins for the titles and step labels
    figure.subplots_adjust(
        left=0.07, right=0.98, bottom=0.45 * inch, top=1 - 0.3 * inch, wspace=0.2, hspace=0.55
    )
    for i, (title, lines) in enumerate(panels):
        axes = figure.add_subplot(rows, cols, i + 1)
        for key, points in lines:
            axes.plot([s for s, _ in points], [v for _, v in points], label=key, linewidth=1)
        if all(v > 0 for _, points in lines for _, v in points):
            axes.set_yscale("log")  # losses of one stage differ by orders of magnitude
        axes.set_title(title, fontsize=9)
        axes.set_xlabel("step", fontsize=8)
        axes.tick_params(labelsize=7)
        axes.legend(fontsize=6, loc="upper right")
    client.log_figure(run_id, figure, artifact)


def log_params(client, run_id: str, params: Mapping[str, Any]) -> None:
    from mlflow.entities import Param

    items = [Param(k, _param_value(v)) for k, v in params.items()]
    for start in range(0, len(items), PARAMS_PER_BATCH):
        client.log_batch(run_id, params=items[start : start + PARAMS_PER_BATCH])


def _param_value(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)
    return text[:MAX_PARAM_LENGTH]


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested config -> ``{"stages.policy.params.n_layer": 4, ...}`` (lists stay values)."""
    if not isinstance(value, Mapping) or (prefix and not value):
        return {prefix: value}
    out: dict[str, Any] = {}
    for key, item in value.items():
        out.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
    return out


# --- pipeline runs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class PipelineTracking:
    """What a pipeline run left in MLflow."""

    run_id: str
    experiment_id: str
    uri: str
    registered: RegisteredVersion | None = None
    stage_runs: dict[str, str] = field(default_factory=dict)


def log_pipeline(result: Any, *, register: bool = True) -> PipelineTracking:
    """Log a finished :class:`d2t2.pipeline.PipelineResult` as one run and register its bundle.

    ``result.config`` is the resolved (typed) config. Registration is the last step
    inside the run: if anything fails before it, no version exists; the one registry call that
    creates the version either succeeds or leaves none. The run ends FINISHED only after the
    version exists, FAILED otherwise.
    """
    import mlflow
    import yaml

    plain = dataclasses.asdict(result.config)
    s = session()
    experiment_id = s.experiment_id(TRAINING_EXPERIMENT)
    with s.call(f"logging pipeline {result.experiment}") as client:
        stage_runs = {n: _stage_run(client, experiment_id, r.key) for n, r in result.stages.items()}
        stage_runs = {n: run for n, run in stage_runs.items() if run is not None}
        trained = [run for n, run in stage_runs.items() if not result.stages[n].cached]
        start = min((r.info.start_time for r in trained), default=None)
        tags = {
            KIND: "pipeline",
            EXPERIMENT: result.experiment,
            "d2t2.method": plain["method"],
            "d2t2.dataset.id": result.dataset_id,
            "d2t2.dataset.digest": result.dataset_digest,
            BUNDLE: str(result.bundle_path),
        }
        for name, stage in result.stages.items():
            tags[f"d2t2.stage.{name}.cached"] = str(stage.cached).lower()
            if stage.resumed_at_step is not None:
                tags[f"d2t2.stage.{name}.resumed_at_step"] = str(stage.resumed_at_step)
            if name in stage_runs:
                tags[f"d2t2.stage.{name}.run_id"] = stage_runs[name].info.run_id
        run_id = start_run(client, experiment_id, result.experiment, tags, start).info.run_id
        dataset = _dataset_input(result.dataset_id, result.dataset_digest)
        with mlflow.start_run(run_id=run_id):  # an exception inside ends the run FAILED
            log_params(client, run_id, _flatten(plain))
            client.log_text(
                run_id, yaml.safe_dump(plain, sort_keys=False), "config/experiment.yaml"
            )
            client.log_inputs(run_id, datasets=[dataset])
            for name, stage in result.stages.items():
                mlflow.log_metrics({f"{name}/{k}": v for k, v in stage.metrics.items()})
            for stage_run in stage_runs.values():
                if PARENT not in stage_run.data.tags:  # first pipeline to use it: adopt it
                    client.set_tag(stage_run.info.run_id, PARENT, run_id)
                    client.log_inputs(stage_run.info.run_id, datasets=[dataset])
            sources = {n: r.info.run_id for n, r in stage_runs.items()}
            _log_curves(client, run_id, sources, "plots/training.png", only=lambda k: "loss" in k)
            evaluation = getattr(result, "evaluation", None)
            if evaluation is not None:
                mlflow.log_metrics({f"eval/{k}": float(v) for k, v in evaluation.metrics.items()})
                client.set_tag(run_id, "d2t2.evaluation.config_hash", evaluation.config_hash)
                if result.evaluation_dir is not None:
                    client.log_artifacts(run_id, str(result.evaluation_dir), "evaluation")
            manifest = json.loads((Path(result.bundle_path) / "manifest.json").read_text())
            client.log_dict(run_id, manifest, "bundle/manifest.json")
            name = plain.get("registered_model_name")
            registered = None
            if register and name:
                registered = register_bundle(client, run_id, result, manifest, str(name))
    return PipelineTracking(
        run_id, experiment_id, s.uri, registered, {n: r.info.run_id for n, r in stage_runs.items()}
    )


def _stage_run(client, experiment_id: str, key: str):
    """The latest finished run that trained the stage with this cache key (None: trained
    before tracking, or under another tracking URI)."""
    runs = client.search_runs(
        [experiment_id],
        filter_string=f"tags.`{STAGE_KEY}` = '{key}' and attributes.status = 'FINISHED'",
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


def _dataset_input(dataset_id: str, digest: str):
    from mlflow.entities import Dataset, DatasetInput, InputTag

    source = json.dumps({"minari_id": dataset_id})
    dataset = Dataset(name=dataset_id, digest=digest, source_type="minari", source=source)
    return DatasetInput(dataset, tags=[InputTag("mlflow.data.context", "training")])
