"""ASHA rungs as evaluations during the policy's one training (docs/sweeps.md).

A sweep trial asks the pipeline for evaluations at the policy steps of its rungs; this callback
evaluates the live policy at each rung step but the last (which the pipeline evaluates as
usual) and hands the metrics to the trial's ``report``. The scheduler can then stop a bad trial
after its first rung, and a trial costs one training of the largest budget instead of one
training per rung. The figures are kept in the stage's folder, keyed by the evaluation
settings, so a trial that reuses the cached policy reports them without training.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

from lightning.pytorch.callbacks import Callback, WeightAveraging

from d2t2.config.load import to_dict
from d2t2.config.schema import ExperimentConfig
from d2t2.home import atomic_write_json, config_hash


class RungEvaluations(Callback):
    def __init__(
        self,
        rungs: Sequence[int],
        report: Callable[[int, dict[str, float]], None],
        directory: Path,
        cfg: ExperimentConfig,
        evaluate: Callable[[object], dict[str, float]],
    ) -> None:
        self.steps = sorted(int(r) for r in rungs)[:-1]
        self.report = report
        self.evaluate = evaluate
        self.record = directory / "rungs" / f"{config_hash(to_dict(cfg.evaluation))}.json"

    def saved(self) -> dict[str, dict[str, float]]:
        try:
            return json.loads(self.record.read_text())
        except (OSError, ValueError):
            return {}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step in self.steps:
            # under ``trainer.ema_decay`` the stage ends with the averaged weights: evaluate
            # those, swapped in and back as Lightning does for a validation epoch
            averaging = [c for c in trainer.callbacks if isinstance(c, WeightAveraging)]
            for callback in averaging:
                callback.on_validation_epoch_start(trainer, pl_module)
            try:
                metrics = self.evaluate(pl_module)
            finally:
                for callback in averaging:
                    callback.on_validation_epoch_end(trainer, pl_module)
            atomic_write_json(self.record, {**self.saved(), str(step): metrics})
            self.report(step, metrics)

    def replay(self) -> None:
        """The policy came from the cache: report the rung evaluations its training recorded."""
        saved = self.saved()
        for step in self.steps:
            if str(step) in saved:
                self.report(step, saved[str(step)])


__all__ = ["RungEvaluations"]
