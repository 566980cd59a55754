"""``d2t2 run EXPERIMENT``: the stages of one method, in order, on one dataset.

Follow one dataset through it::

    experiment config -> dataset (made by its recipe once) -> Trajectories -> TrajectoryDataModule
      value     IQL                       -> labels value = V(s_t), q_value = Q(s_t, a_t), and
                                             guidance_target = s_{j*} (eq. 4, steering_gamma)
      guidance  g_zeta (eq. 5)            -> label guidance = g_zeta(s_{t-k+1..t})
      latent    VAE (eq. 7)               -> labels latent, latent_target (posterior means)
      policy    DT family (Algorithm 2)    trained on the method's training column
    -> a policy bundle (safetensors + manifest) -> evaluation -> MLflow run + registered version

Which stages run, what the policy trains on and what the bundle keeps come from the method's
record (:mod:`d2t2.methods`); what each stage derives from the data, how its budget counts and
which label columns it produces come from the stage (:mod:`d2t2.stages`). Each trained stage is
cached (:mod:`d2t2.pipeline.stage_runner`): a rerun, or a sweep trial that changes only later
stages, loads finished stages instead of training them again.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2t2.config.load import load_experiment, parse_overrides
from d2t2.config.schema import ExperimentConfig, TrainerConfig
from d2t2.errors import ConfigError
from d2t2.home import d2t2_home, file_lock, inside
from d2t2.methods import Method, get_method
from d2t2.pipeline.context import RunContext
from d2t2.pipeline.stage_runner import (
    StagePlan,
    StageResult,
    check_every_stage_fits,
    plan_stage,
    run_stage,
)

#: What ``--smoke`` shrinks: a handful of steps per stage, a small dataset, two episodes of
#: evaluation. Stage budgets are set per configured stage and the recipe's own costs by its
#: ``smoke_params`` (see :func:`smoke_overrides`).
SMOKE_DATA = {"data.episodes": 40, "data.batches_per_epoch": 4, "data.batch_size": 8}
SMOKE_STEPS = 4

#: ``report(step, metrics)``: called with the evaluation of the policy at each rung step.
RungReport = Callable[[int, dict[str, float]], None]


@dataclass
class PipelineResult:
    experiment: str
    config: ExperimentConfig
    method: Method
    dataset_id: str
    dataset_digest: str
    stages: dict[str, StageResult]
    bundle_path: Path
    #: The policy's rollouts under the experiment's evaluation config (None: not evaluated).
    evaluation: Any = None
    evaluation_dir: Path | None = None
    #: The MLflow run and registered version (:class:`d2t2.tracking.PipelineTracking`).
    tracking: Any = None


def smoke_overrides(experiment: str | Any) -> dict[str, Any]:
    """Overrides that make any experiment (a name, or its composed config) finish in seconds
    (tests, install checks)."""
    from d2t2.collect import get_recipe

    cfg = load_experiment(experiment) if isinstance(experiment, str) else experiment
    overrides: dict[str, Any] = dict(SMOKE_DATA)
    if cfg.data.recipe is not None:
        for key, value in get_recipe(cfg.data.recipe).smoke_params.items():
            overrides[f"data.recipe_params.{key}"] = value
    overrides["evaluation.episodes"] = 2
    overrides["evaluation.num_envs"] = 2
    for stage_name in cfg.stages:
        overrides[f"stages.{stage_name}.trainer.max_steps"] = SMOKE_STEPS
        overrides[f"stages.{stage_name}.trainer.val_check_interval"] = None
        overrides[f"stages.{stage_name}.batch_size"] = None  # data.batch_size's 8
    return overrides


def quiet_lightning() -> None:
    """Hide Lightning's per-fit banners and the warnings that do not apply to these stages
    (tiny smoke epochs, IQL's manual optimisation checkpointed between updates, a mid-epoch
    resume, which :class:`~d2t2.pipeline.resume.ExactResume` makes exact)."""
    import logging
    import warnings

    logging.getLogger("lightning.pytorch.utilities.rank_zero").setLevel(logging.WARNING)
    for message in (
        r"`isinstance\(treespec, LeafSpec\)` is deprecated",
        r"The number of training batches",
        r"Using ModelCheckpoint with manual optimization",
        r"You're resuming from a checkpoint that ended before the epoch ended",
    ):
        warnings.filterwarnings("ignore", message=message)


def resolve_config(
    experiment: str, overrides: Sequence[str] | Mapping[str, Any] = (), smoke: bool = False
) -> ExperimentConfig:
    """The validated config of a run, loaded once: ``--smoke`` budgets for the experiment as
    composed, then the user's overrides."""
    pairs = dict(overrides) if isinstance(overrides, Mapping) else parse_overrides(overrides)
    profile = smoke_overrides if smoke else None
    return apply_precision(load_experiment(experiment, pairs, profile))


def apply_precision(cfg: ExperimentConfig) -> ExperimentConfig:
    """Resolve ``cfg.precision`` for this machine (d2t2.hardware) and set the Trainer precision
    of every stage from it: bf16 mixed precision for the stages that take it (the transformers,
    ``StageModule.mixed_precision``; under ``auto`` only those wide enough for bf16 to pay,
    :func:`d2t2.hardware.bf16_pays`), fp32 for the others (IQL's TD targets and the VAE's KL
    are precision-sensitive and cheap). A stage whose ``trainer.precision`` is set to anything
    but the default keeps it. The resolved values enter the stage keys and the logged config."""
    from d2t2.hardware import (
        TRAINER_PRECISION,
        accelerator_problem,
        bf16_pays,
        resolve_precision,
    )
    from d2t2.stages import STAGES
    from d2t2.stages.common import constructor_defaults

    default = TrainerConfig().precision
    automatic = cfg.precision == "auto"
    cfg.precision = resolve_precision(cfg.precision)
    for name, stage in cfg.stages.items():
        problem = accelerator_problem(stage.trainer.accelerator)
        if problem:
            raise ConfigError(f"stages.{name}.trainer.accelerator: {problem}")
        if stage.trainer.precision != default:
            continue
        stage_cls = STAGES.get(stage.kind)
        takes_it = getattr(stage_cls, "mixed_precision", False)
        if takes_it and automatic:
            width = stage.params.get("n_embd", constructor_defaults(stage_cls)["n_embd"])
            takes_it = bf16_pays(width, stage.trainer.accelerator)
        stage.trainer.precision = TRAINER_PRECISION[cfg.precision if takes_it else "fp32"]
    return cfg


def run_pipeline(
    experiment: str,
    overrides: Sequence[str] | Mapping[str, Any] = (),
    *,
    smoke: bool = False,
    home: Path | None = None,
    progress: bool = True,
    evaluate: bool = True,
    register: bool = True,
    rungs: Sequence[int] = (),
    report: RungReport | None = None,
) -> PipelineResult:
    """Train every stage of the experiment's method (reusing cached ones), export a bundle,
    evaluate it (``evaluate``), log the run to MLflow and register the bundle (``register``).

    ``rungs`` (steps of the method's last stage, the policy) with ``report``: that stage is
    evaluated at each of those steps of its one training and ``report(step, metrics)`` is
    called (ASHA sweeps, docs/sweeps.md)."""
    import lightning as L
    import torch

    from d2t2.pipeline.dataset import prepare_data
    from d2t2.pipeline.export import export_bundle
    from d2t2.tracking import log_pipeline

    quiet_lightning()
    cfg = resolve_config(experiment, overrides, smoke)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    torch.set_num_threads(cfg.torch_threads)
    run = RunContext(
        experiment,
        cfg,
        get_method(cfg.method),
        prepare_data(cfg),
        (home or d2t2_home()).resolve(),
        progress,
    )
    results = train_stages(run, rungs, report)

    modules = {n: r.module for n, r in results.items()}
    keys = {n: r.key for n, r in results.items()}
    # Concurrent sweep trials can map to the same bundle and evaluation folders (both keyed by
    # stage keys / evaluation settings only): one trial at a time exports, evaluates and logs.
    with file_lock(inside(run.home, "bundles", experiment, "export")):
        bundle_path = export_bundle(run, modules, keys)
        result = PipelineResult(
            experiment,
            cfg,
            run.method,
            run.data.dataset_id,
            run.data.digest,
            results,
            bundle_path,
        )
        if evaluate:
            result.evaluation, result.evaluation_dir = evaluate_pipeline_bundle(
                result, run.home, progress
            )
        # Logged and registered only now that the bundle exists: no half-registered version.
        result.tracking = log_pipeline(result, register=register)
    return result


def train_stages(
    run: RunContext, rungs: Sequence[int] = (), report: RungReport | None = None
) -> dict[str, StageResult]:
    """The method's stages in order, each trained or loaded from the cache, each attaching its
    label columns to the DataModule for the next."""
    check_every_stage_fits(run)
    results: dict[str, StageResult] = {}
    dm = run.data.dm
    for name in run.method.stages:
        upstream = {n: r.module for n, r in results.items()}
        plan = plan_stage(name, run, upstream)
        callbacks = rung_callbacks(run, plan, upstream, rungs, report)
        # Concurrent sweep trials sharing a stage: one trains it, the others wait and load it.
        shared_batch_size, dm.batch_size = dm.batch_size, plan.batch_size
        try:
            with file_lock(plan.directory):
                results[name] = run_stage(plan, dm, progress=run.progress, callbacks=callbacks)
        finally:
            dm.batch_size = shared_batch_size
        if results[name].cached:
            for callback in callbacks:
                callback.replay()
    return results


def rung_callbacks(
    run: RunContext,
    plan: StagePlan,
    upstream: dict[str, Any],
    rungs: Sequence[int],
    report: RungReport | None,
) -> list[Any]:
    """ASHA's evaluations at ``rungs`` during the method's last stage (the one that makes the
    actor's module), none for the stages before it."""
    if not rungs or report is None or plan.name != run.method.stages[-1]:
        return []
    from d2t2.pipeline.rungs import RungEvaluations

    def evaluate_now(module):
        return evaluate_live_stage(run, {**upstream, plan.name: module}, module)

    return [RungEvaluations(rungs, report, plan.directory, run.config, evaluate_now)]


def evaluate_bundle_under(cfg: ExperimentConfig, bundle_path: Path, progress: bool):
    """Roll a bundle out under the experiment's evaluation config (docs/evaluation.md)."""
    from d2t2.evaluation import evaluate_bundle

    settings = cfg.evaluation
    return evaluate_bundle(
        bundle_path,
        episodes=settings.episodes,
        num_envs=settings.num_envs,
        seed=settings.seed,
        rtg_grid=list(settings.rtg_targets) or None,
        progress=progress,
    )


def evaluate_live_stage(run: RunContext, modules: dict[str, Any], stage) -> dict[str, float]:
    """Export the stage being trained (as it is now, one of ``modules``) with the finished
    upstream stages into a scratch bundle and evaluate it under the experiment's evaluation
    config."""
    import tempfile

    from d2t2.pipeline.export import export_bundle

    was_training = stage.training
    stage.eval()
    try:
        with tempfile.TemporaryDirectory(prefix="d2t2-rung-") as scratch:
            path = export_bundle(run, modules, {}, root=Path(scratch), folder="bundle")
            evaluation = evaluate_bundle_under(run.config, path, progress=False)
    finally:
        stage.train(was_training)
    return {k: float(v) for k, v in evaluation.metrics.items()}


def evaluate_pipeline_bundle(result: PipelineResult, home: Path, progress: bool):
    from d2t2.evaluation import write_results

    evaluation = evaluate_bundle_under(result.config, result.bundle_path, progress)
    # keyed by the bundle too: trials of a sweep evaluate different bundles of one experiment
    out = inside(
        home, "evaluations", result.experiment, result.bundle_path.name, evaluation.config_hash
    )
    write_results(evaluation, out)
    return evaluation, out


__all__ = [
    "PipelineResult",
    "evaluate_bundle_under",
    "quiet_lightning",
    "resolve_config",
    "run_pipeline",
    "smoke_overrides",
]
