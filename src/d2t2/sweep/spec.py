"""A sweep file, read and checked: :class:`SweepSpec`.

The file is merged onto the :class:`~d2t2.config.schema.SweepConfig` schema (unknown keys and
wrong types are one line, as for experiments), its ``problems()`` check ranges and structure,
the metrics are checked against the evaluation engine's list, and the experiment is composed at
the points a trial can take - all before Ray starts (docs/sweeps.md).
"""

from __future__ import annotations

import hashlib
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from d2t2.config import config_root, load_experiment
from d2t2.config.load import RENAMED, describe_error, read_yaml
from d2t2.config.schema import Dimension, SweepConfig
from d2t2.errors import ConfigError
from d2t2.evaluation.metrics import is_metric


@dataclass(frozen=True)
class SweepSpec:
    name: str
    path: Path
    text: str
    experiment: str
    description: str = ""
    smoke: bool = False
    fixed: dict[str, Any] = field(default_factory=dict)
    space: tuple[Dimension, ...] = ()
    design: str = "grid"
    centre: dict[str, Any] = field(default_factory=dict)
    seeds: tuple[int, ...] = (0,)
    num_samples: int = 1
    metric: str = "return_mean"
    mode: str = "max"
    report: tuple[str, ...] = ()
    scheduler: dict[str, Any] | None = None
    resources: dict[str, float] = field(default_factory=lambda: {"cpu": 1.0})
    max_concurrent: int | None = None
    max_failures: int = 1
    register: bool = False
    reference: dict[str, Any] | None = None

    @property
    def keys(self) -> list[str]:
        return [d.key for d in self.space]

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]

    @property
    def rungs(self) -> list[int]:
        """Policy steps at which a trial reports an evaluation (ASHA); empty: once, at the end."""
        return [int(x) for x in self.scheduler["rungs"]] if self.scheduler else []

    def points(self) -> list[dict[str, Any]] | None:
        """The swept points of a one-factor or all-grid design (None: sampled dimensions)."""
        if self.design == "one-factor":
            points = [dict(self.centre)]
            for dim in self.space:
                for value in dim.values:
                    if value != self.centre[dim.key]:
                        points.append({**self.centre, dim.key: value})
            return points
        if all(d.kind == "grid" for d in self.space):
            return [
                dict(zip(self.keys, combo, strict=True))
                for combo in itertools.product(*(d.values for d in self.space))
            ]
        return None

    def trial_count(self) -> int:
        """How many trials Ray Tune makes: every grid point (or one-factor point) once per seed,
        ``num_samples`` times (sampled keys draw anew each time)."""
        if self.design == "one-factor":
            return len(self.points() or []) * len(self.seeds)
        grid = math.prod(len(d.values) for d in self.space if d.kind == "grid")
        return grid * len(self.seeds) * self.num_samples


def sweeps_root() -> Path:
    """``sweeps/`` beside ``conf/`` (where a bare sweep name is looked up)."""
    return config_root().parent / "sweeps"


def resolve_sweep_path(path_or_name: str | Path) -> Path:
    path = Path(path_or_name)
    if path.is_file():
        return path.resolve()
    if path.suffix == "" and (sweeps_root() / f"{path}.yaml").is_file():
        return (sweeps_root() / f"{path}.yaml").resolve()
    known = ", ".join(sorted(p.stem for p in sweeps_root().glob("*.yaml"))) or "none"
    raise ConfigError(f"no sweep file {str(path_or_name)!r} (sweeps in {sweeps_root()}: {known})")


def load_sweep(path_or_name: str | Path) -> SweepSpec:
    """Read and check a sweep file; every error is one :class:`ConfigError` line."""
    path = resolve_sweep_path(path_or_name)
    where = str(path)
    raw = read_yaml(path)
    try:
        cfg: SweepConfig = OmegaConf.to_object(
            OmegaConf.merge(OmegaConf.structured(SweepConfig), raw)
        )
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: {describe_error(err)}") from None
    if cfg.experiment == "???":
        raise ConfigError(f"{where}: 'experiment' must name a base experiment (e.g. tailgate-d2t2)")
    problems = cfg.problems()
    for metric in (cfg.metric, *cfg.report):
        if not is_metric(metric):
            problems.setdefault(
                "metric" if metric == cfg.metric else "report",
                f"{metric!r} is not an evaluation metric (docs/evaluation.md)",
            )
    for key in (*cfg.fixed, *cfg.space):
        head = key.split(".")[0]
        if head in RENAMED:
            problems.setdefault(key, RENAMED[head])
    if problems:
        key, message = next(iter(problems.items()))
        raise ConfigError(f"{where}: {key}: {message}")
    spec = SweepSpec(
        name=cfg.name or path.stem,
        path=path,
        text=path.read_text(),
        experiment=cfg.experiment,
        description=cfg.description,
        smoke=cfg.smoke,
        fixed=dict(cfg.fixed),
        space=cfg.dimensions(),
        design=cfg.design,
        centre=dict(cfg.centre),
        seeds=tuple(cfg.seeds),
        num_samples=cfg.num_samples,
        metric=cfg.metric,
        mode=cfg.mode,
        report=tuple(cfg.report),
        scheduler=None
        if cfg.scheduler is None
        else {
            "type": cfg.scheduler.type,
            "rungs": list(cfg.scheduler.rungs),
            "grace_period": cfg.scheduler.grace_period,
            "reduction_factor": cfg.scheduler.reduction_factor,
        },
        resources={"cpu": 1.0, **{k: float(v) for k, v in cfg.resources.items()}},
        max_concurrent=cfg.max_concurrent,
        max_failures=cfg.max_failures,
        register=cfg.register,
        reference=cfg.reference,
    )
    if spec.scheduler and spec.trial_count() == 1:
        raise ConfigError(f"{where}: scheduler: an ASHA scheduler needs more than one trial")
    check_points(spec)
    return spec


def check_points(spec: SweepSpec) -> None:
    """Compose the experiment at the points a trial can take (every value of every key, or every
    point when there are few), so an unknown key or a bad value fails now, not inside Ray. The
    schemas' range checks (e.g. heads that do not divide a width) run on every point."""
    base = {**spec.fixed, "seed": spec.seeds[0]}
    try:
        load_experiment(spec.experiment, base)
    except ConfigError as err:
        raise ConfigError(f"{spec.path}: fixed: {err}") from None
    points = spec.points()
    if points is None or len(points) > 200:
        first = {d.key: d.values[0] if d.discrete else d.low for d in spec.space}
        points = [first]
        for dim in spec.space:
            options = dim.values[1:] if dim.discrete else (dim.high,)
            points.extend({**first, dim.key: v} for v in options)
    for point in points:
        try:
            load_experiment(spec.experiment, {**base, **point})
        except ConfigError as err:
            swept = ", ".join(f"{k}={v}" for k, v in point.items())
            raise ConfigError(f"{spec.path}: space point ({swept}): {err}") from None


__all__ = ["SweepSpec", "check_points", "load_sweep", "resolve_sweep_path", "sweeps_root"]
