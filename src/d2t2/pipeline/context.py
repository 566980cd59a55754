"""One run of an experiment, as every step below ``run_pipeline`` sees it: built once, passed
down (instead of the experiment, its config, method, data and home as separate arguments)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from d2t2.config.schema import ExperimentConfig
from d2t2.methods import Method
from d2t2.pipeline.dataset import PreparedData


@dataclass(frozen=True)
class RunContext:
    #: the experiment's name (bundles and evaluations are filed under it)
    experiment: str
    #: the resolved, validated config (overrides, ``--smoke`` and precision applied)
    config: ExperimentConfig
    method: Method
    data: PreparedData
    #: the d2t2 home the stage cache, bundles and evaluations live in
    home: Path
    progress: bool = True


__all__ = ["RunContext"]
