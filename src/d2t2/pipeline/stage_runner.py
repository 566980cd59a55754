"""One stage of a pipeline: its params, its cache key, training (or loading it from the cache),
and the label columns it attaches for the stages after it.

A trained stage is cached under ``$D2T2_HOME/stages/<stage>/<key>``: ``model.safetensors``,
``labels.npz`` (its label columns), ``params.json``, ``fit.yaml`` (retrain it alone with
``d2t2 fit``) and, last, ``done.json``. Every file is written atomically (``d2t2.home``), and an
entry that fails to load is treated as missing: one warning line, then the stage is trained again
(an interrupted training resumes from its ``last.ckpt`` if that checkpoint is readable).
"""

from __future__ import annotations

import json
import logging
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from d2t2.config.load import to_dict
from d2t2.config.schema import ExperimentConfig, TrainerConfig
from d2t2.errors import ConfigError, first_line
from d2t2.home import (
    atomic_path,
    atomic_savez,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    inside,
)
from d2t2.memory import over_budget
from d2t2.methods import Method
from d2t2.pipeline.context import RunContext
from d2t2.stages.common import DataFacts, constructor_defaults

log = logging.getLogger("d2t2")
#: The stage params that size its memory, named when it does not fit (d2t2.memory).
SIZE_KEYS = ("n_embd", "n_layer", "n_head", "hidden_dim", "context_length", "max_timestep")
#: The data settings that shape a stage's batches (the window length is a stage param).
LOADER_KEYS = ("batch_size", "val_fraction", "sampling", "batches_per_epoch")


@dataclass
class StageResult:
    name: str
    key: str
    directory: Path
    module: Any
    cached: bool
    metrics: dict[str, float] = field(default_factory=dict)
    #: the training went on from an interrupted one's checkpoint at this step (None: it ran
    #: from the start). Its weights are then not those an uninterrupted run under the same key
    #: gets: the data order does not resume (issue 32, item 4).
    resumed_at_step: int | None = None


def stage_params(
    name: str, cfg: ExperimentConfig, facts: DataFacts, method: Method, upstream: dict[str, Any]
) -> tuple[dict[str, Any], int]:
    """The stage's constructor arguments (what the data and the method decide, the settings a
    rule takes from the data where the config is silent, then the configured
    hyperparameters) and the Trainer's ``max_steps``."""
    from d2t2.stages import STAGES

    stage_cfg = cfg.stages[name]
    stage_cls = STAGES[stage_cfg.kind]
    budget_params, trainer_steps = stage_cls.budget(stage_cfg.trainer.max_steps)
    derived = stage_cls.params_from_data(facts, method, upstream)
    ruled = stage_cls.settings_from_data(stage_cfg.params, facts, method)
    return {**derived, **ruled, **budget_params, **stage_cfg.params}, trainer_steps


def stage_batch_size(name: str, cfg: ExperimentConfig) -> int:
    """The stage's own ``batch_size``, else ``data.batch_size``."""
    own = cfg.stages[name].batch_size
    return cfg.data.batch_size if own is None else int(own)


def stage_key(
    name: str, params: dict[str, Any], cfg: ExperimentConfig, dataset: str, inputs: str
) -> str:
    """What the stage learns from: its params and budget, how batches are made, the dataset,
    the seed and the label columns it may read (a new eq. 4 gamma changes ``guidance_target``
    without touching the value stage)."""
    trainer = to_dict(cfg.stages[name].trainer)
    loader = {k: getattr(cfg.data, k) for k in LOADER_KEYS}
    loader["batch_size"] = stage_batch_size(name, cfg)
    return config_hash(name, params, trainer, loader, dataset, cfg.seed, inputs)


@dataclass(frozen=True)
class StagePlan:
    """Everything one stage of a run is trained (or loaded) from: :func:`plan_stage`."""

    name: str
    stage_cls: type
    params: dict[str, Any]
    trainer_steps: int
    trainer: TrainerConfig
    batch_size: int
    directory: Path
    #: the run's seed (part of the key): every stage's training starts from it
    seed: int = 0
    #: the run settings its derived labels follow, as the stage class names them
    #: (``label_settings``: the value stage's eq. 4 ``steering_gamma``); not in the key
    label_settings: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return self.directory.name


def _sized_stage(name: str, run: RunContext, upstream: dict[str, Any]):
    """Stage ``name``'s class, params, Trainer steps and batch size, refused in one line when
    its memory estimate does not fit the budget (:mod:`d2t2.memory`)."""
    from d2t2.stages import STAGES

    cfg = run.config
    params, trainer_steps = stage_params(name, cfg, run.data.facts, run.method, upstream)
    stage_cls = STAGES[cfg.stages[name].kind]
    batch_size = stage_batch_size(name, cfg)
    problem = over_budget(stage_cls.memory_estimate(params, batch_size))
    if problem:
        sizes = {k: params[k] for k in SIZE_KEYS if k in params}
        shown = ", ".join(f"{k} {v}" for k, v in {**sizes, "batch_size": batch_size}.items())
        raise ConfigError(f"stage {name} ({shown}) {problem}")
    return stage_cls, params, trainer_steps, batch_size


def plan_stage(name: str, run: RunContext, upstream: dict[str, Any]) -> StagePlan:
    """The plan of stage ``name`` of ``run``, after the ``upstream`` stages' modules."""
    from d2t2.pipeline.dataset import labels_digest

    cfg, data = run.config, run.data
    stage_cls, params, trainer_steps, batch_size = _sized_stage(name, run, upstream)
    key = stage_key(name, params, cfg, data.digest, labels_digest(data.dm.trajectories))
    return StagePlan(
        name,
        stage_cls,
        params,
        trainer_steps,
        cfg.stages[name].trainer,
        batch_size,
        inside(run.home, "stages", name, key),
        int(cfg.seed),
        {setting: getattr(cfg, setting) for setting in stage_cls.label_settings},
    )


def check_every_stage_fits(run: RunContext) -> None:
    """Size every stage of the method against the memory budget before the first trains (no
    cache keys: the label columns they hash do not exist yet). A stage that reads an earlier
    one's hyperparameters (the policy, the VAE's ``latent_dim``) sees that stage's params in
    place of its module."""
    sized: dict[str, Any] = {}
    for name in run.method.stages:
        stage_cls, params, _, _ = _sized_stage(name, run, sized)
        hparams = {**constructor_defaults(stage_cls), **params}
        sized[name] = SimpleNamespace(hparams=SimpleNamespace(**hparams))


def run_stage(plan: StagePlan, dm, *, progress: bool, callbacks: Sequence[Any] = ()) -> StageResult:
    """Train the stage (or load it from ``plan.directory``), then attach its label columns to
    ``dm`` for the stages after it. The caller holds the directory's lock."""
    result = _load(plan)
    if result is None:
        result = _train(plan, dm, progress, callbacks)
    columns = _cached_labels(
        plan.directory / "labels.npz", lambda: result.module.compute_labels(dm.trajectories)
    )
    dm.attach_labels(**result.module.derive_labels(columns, dm.trajectories, **plan.label_settings))
    return result


# --- the cache -------------------------------------------------------------------------------


def _load(plan: StagePlan) -> StageResult | None:
    """The cached stage, or None when it is missing or does not load (then retrained)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    name, directory = plan.name, plan.directory
    done = directory / "done.json"
    if not done.is_file():
        return None
    try:
        info = json.loads(done.read_text())
        module = plan.stage_cls(**plan.params)
        module.load_state_dict(load_file(directory / "model.safetensors"))
    except (OSError, ValueError, RuntimeError, SafetensorError) as err:
        reason = first_line(err)
        done.unlink(missing_ok=True)
        checkpoint = directory / "checkpoints" / "last.ckpt"
        if isinstance(err, RuntimeError) and checkpoint.is_file():
            # weights of another version of the stage (keys or shapes it no longer has): the
            # entry's checkpoint is of that version too, resuming from it would fail the same way
            checkpoint.replace(checkpoint.with_suffix(".ckpt.broken"))
            log.warning(
                "d2t2: stage %s cache %s does not fit this version of the stage (%s); training "
                "it from the start",
                name,
                directory,
                reason,
            )
            return None
        log.warning(
            "d2t2: stage %s cache %s is unreadable (%s); training it again", name, directory, reason
        )
        return None
    module.eval()
    return StageResult(
        name,
        directory.name,
        directory,
        module,
        True,
        info.get("metrics", {}),
        info.get("resumed_at_step"),
    )


def _cached_labels(path: Path, compute) -> dict[str, np.ndarray]:
    """A stage's label columns, computed once and kept beside its weights."""
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as saved:
                return {name: saved[name] for name in saved.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            log.warning("d2t2: label cache %s is unreadable (%s); computing it again", path, err)
    import torch

    with torch.no_grad():
        columns = compute()
    atomic_savez(path, **columns)
    return columns


def _resumable(checkpoint: Path) -> bool:
    """A readable checkpoint (torch's zip format with its central directory intact and the
    pickle torch writes in it); a truncated or foreign one is moved aside so training starts
    over instead of failing on every rerun."""
    if not checkpoint.is_file():
        return False
    if zipfile.is_zipfile(checkpoint):
        with zipfile.ZipFile(checkpoint) as archive:
            if any(n.endswith("/data.pkl") or n == "data.pkl" for n in archive.namelist()):
                return True
    log.warning(
        "d2t2: checkpoint %s is truncated or not a torch checkpoint; training this stage from "
        "the start",
        checkpoint,
    )
    checkpoint.replace(checkpoint.with_suffix(".ckpt.broken"))
    return False


def _train(plan: StagePlan, dm, progress: bool, callbacks: Sequence[Any]) -> StageResult:
    import lightning as L
    from safetensors.torch import save_file

    from d2t2.pipeline.resume import ExactResume

    directory = plan.directory
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_json(directory / "params.json", plan.params)
    write_fit_config(plan, dm)
    # From the run's seed, not from wherever the stages before left the global generators (a
    # stage trained in this process or loaded from the cache leaves them in different states):
    # the weights are a function of the key, in any run and in any order of the trials that
    # share the stage. The first stage of a run starts where it always did.
    L.seed_everything(plan.seed, workers=True, verbose=False)
    module = plan.stage_cls(**plan.params)
    trainer = build_trainer(plan, progress, dm.batches_per_epoch, callbacks)
    last = directory / "checkpoints" / "last.ckpt"
    resumed_at_step = _checkpoint_step(last) if _resumable(last) else None
    if resumed_at_step is not None:
        log.warning(
            "d2t2: stage %s resumes an interrupted training at step %d (recorded in %s and the "
            "run's tags)",
            plan.name,
            resumed_at_step,
            directory / "done.json",
        )
    trainer.fit(module, datamodule=dm, ckpt_path=str(last) if resumed_at_step is not None else None)
    module.eval()
    metrics = {
        k: float(v)
        for k, v in trainer.callback_metrics.items()
        if getattr(v, "numel", lambda: 1)() == 1
    }
    state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
    with atomic_path(directory / "model.safetensors") as tmp:
        save_file(state, tmp)
    (directory / "labels.npz").unlink(missing_ok=True)  # labels of an older training
    (resume,) = (c for c in trainer.callbacks if isinstance(c, ExactResume))
    done = {
        "metrics": metrics,
        "steps": trainer.global_step,
        "resumed_at_step": resumed_at_step,
        # whether the resumed batches and random draws were an uninterrupted run's
        "resumed_exactly": resume.exact,
    }
    atomic_write_json(directory / "done.json", done)
    return StageResult(plan.name, plan.key, directory, module, False, metrics, resumed_at_step)


def _checkpoint_step(checkpoint: Path) -> int:
    """The training step a Lightning checkpoint was saved at (-1 where the file holds more
    than plain tensors and numbers: Lightning reads it in full when it resumes)."""
    import pickle

    import torch

    # weights_only: the step is a plain int, and nothing else of the file needs unpickling
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, AttributeError):
        return -1
    return int(state.get("global_step", -1))


def write_fit_config(plan: StagePlan, dm) -> Path:
    """A LightningCLI config that retrains this stage alone: ``d2t2 fit --config fit.yaml``.

    The label columns the stage reads from earlier stages are saved beside it
    (``input_labels.npz``), so the file is self-contained.
    """
    import yaml

    data = {
        "source": dm.source,
        "context_length": dm.context_length,
        "batch_size": dm.batch_size,
        "val_fraction": dm.val_fraction,
        "seed": dm.seed,
        "sampling": dm.sampling,
        "batches_per_epoch": dm.batches_per_epoch,
    }
    directory = plan.directory
    labels = dm.trajectories.labels
    if labels:
        atomic_savez(directory / "input_labels.npz", **labels)
        data["labels"] = str(directory / "input_labels.npz")
    config = {
        "model": {
            "class_path": f"d2t2.stages.{plan.stage_cls.__name__}",
            "init_args": plan.params,
        },
        "data": data,
        "trainer": {
            **trainer_settings(plan, dm.batches_per_epoch),
            "default_root_dir": str(directory / "fit"),
            **({"callbacks": [averaging]} if (averaging := weight_averaging(plan.trainer)) else {}),
        },
        # the seed the stage's training starts from in `d2t2 run` (:func:`_train`)
        "seed_everything": plan.seed,
    }
    return atomic_write_text(directory / "fit.yaml", yaml.safe_dump(config, sort_keys=False))


def trainer_settings(plan: StagePlan, batches_per_epoch: int) -> dict[str, Any]:
    """The Trainer arguments that decide what the stage learns: the ones `d2t2 run` trains it
    with and its ``fit.yaml`` retrains it with."""
    trainer_cfg = plan.trainer
    val_every = trainer_cfg.val_check_interval
    return {
        "max_steps": int(plan.trainer_steps),
        # One batch is one update for every stage, so this many epochs hold the budget (and
        # the progress bar can show "epoch i/n").
        "max_epochs": -(-int(trainer_cfg.max_steps) // batches_per_epoch),
        "val_check_interval": val_every,
        "check_val_every_n_epoch": None if val_every else 1,
        "accelerator": trainer_cfg.accelerator,
        "devices": trainer_cfg.devices,
        "precision": trainer_cfg.precision,
        "gradient_clip_val": (
            trainer_cfg.gradient_clip_val if plan.stage_cls.trainer_clips_gradients else None
        ),
        "log_every_n_steps": trainer_cfg.log_every_n_steps,
    }


#: the callback of ``trainer.ema_decay``
EMA_CALLBACK = "lightning.pytorch.callbacks.EMAWeightAveraging"


def weight_averaging(trainer_cfg: TrainerConfig) -> dict[str, Any] | None:
    """``trainer.ema_decay``'s callback as a LightningCLI ``class_path`` entry (None when
    off): what `d2t2 run` trains with and ``fit.yaml`` names. ``use_buffers`` False: the
    buffers are the stage's normalisation statistics, fixed in ``setup``, which torch then
    copies instead of averaging."""
    if trainer_cfg.ema_decay is None:
        return None
    return {
        "class_path": EMA_CALLBACK,
        "init_args": {"decay": float(trainer_cfg.ema_decay), "use_buffers": False},
    }


def build_trainer(
    plan: StagePlan, progress: bool, batches_per_epoch: int, callbacks: Sequence[Any] = ()
):
    import lightning as L
    from lightning.pytorch.callbacks import EMAWeightAveraging, ModelCheckpoint

    from d2t2.pipeline.progress import progress_callback
    from d2t2.pipeline.resume import ExactResume
    from d2t2.tracking import stage_logger

    name, trainer_cfg, trainer_steps = plan.name, plan.trainer, plan.trainer_steps
    directory = plan.directory
    checkpoints = ModelCheckpoint(
        dirpath=directory / "checkpoints",
        save_last=True,
        every_n_train_steps=max(1, trainer_steps // 4),
        save_top_k=0,
    )
    all_callbacks = [checkpoints, ExactResume(directory / "checkpoints")]
    if (averaging := weight_averaging(trainer_cfg)) is not None:
        # before the caller's: a rung evaluation after a step sees the average of that step
        all_callbacks.append(EMAWeightAveraging(**averaging["init_args"]))
    all_callbacks += callbacks
    if progress:
        all_callbacks.append(progress_callback(name))
    return L.Trainer(
        **trainer_settings(plan, batches_per_epoch),
        logger=stage_logger(name, to_dict(trainer_cfg), directory),
        callbacks=all_callbacks,
        enable_progress_bar=progress,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        deterministic=False,
    )


__all__ = [
    "LOADER_KEYS",
    "StagePlan",
    "StageResult",
    "build_trainer",
    "check_every_stage_fits",
    "plan_stage",
    "run_stage",
    "stage_batch_size",
    "stage_key",
    "stage_params",
]
