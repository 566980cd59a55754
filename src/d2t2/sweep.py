"""``d2t2 sweep SWEEP_FILE``: Ray Tune sweeps of an experiment's hyperparameters, in MLflow.

A sweep file (``sweeps/*.yaml``, schema in docs/sweeps.md) names a base experiment, overrides
``fixed`` for every trial, a search ``space`` over config keys (``grid`` / ``choice`` /
``uniform`` / ``loguniform``), the ``seeds``, the ``metric`` and its ``mode``, and optionally an
ASHA ``scheduler`` and the ``resources`` of a trial. Two designs:

* ``grid`` (default): Ray Tune's cartesian product of the grid keys, sampled keys drawn
  ``num_samples`` times, each point once per seed;
* ``one-factor``: every key moves alone around ``centre`` (the appendix's Tables 5-8): the centre
  point once, plus each other value of each key, each point once per seed.

Each trial is one :func:`d2t2.pipeline.run_pipeline` with the point's overrides, evaluated by the
pipeline. Stages the swept keys do not touch have the same cache key in every trial, so they are
trained once (under a file lock: a concurrent trial waits for it) and reused. Each trial's
pipeline run becomes a child of the sweep's MLflow run; at the end the results table (mean +-
s.e. over seeds per value, laid out like the paper's tables) is written as Markdown and CSV with
a plot, printed and logged to the sweep's run.

Everything in the file is checked before Ray starts: a bad file is one
:class:`~d2t2.errors.ConfigError` line. A sweep interrupted (Ctrl-C, killed driver) continues
with ``--resume`` (``Tuner.restore``): finished trials are kept, unfinished ones rerun (their
finished stages come from the stage cache). A trial that raises is retried ``max_failures``
times, then reported with its error while the others go on.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2t2.errors import ConfigError, D2T2Error

DESIGNS = ("grid", "one-factor")
DIMENSION_KINDS = ("grid", "choice", "uniform", "loguniform")
TOP_LEVEL_KEYS = {
    "name",
    "description",
    "experiment",
    "smoke",
    "fixed",
    "space",
    "design",
    "centre",
    "seeds",
    "num_samples",
    "metric",
    "mode",
    "report",
    "scheduler",
    "resources",
    "max_concurrent",
    "max_failures",
    "register",
    "reference",
}
#: Metrics the evaluation engine reports (d2t2.evaluation.metrics); others end in ``_rate``.
KNOWN_METRICS = {
    "return_mean",
    "return_se",
    "length_mean",
    "normalized_score_mean",
    "normalized_score_se",
    "success_rate",
    "crash_rate",
    "pct_optimal",
    "optimal_success",
}
#: Extra rows of the results tables, when the trials report them.
DEFAULT_REPORT = (
    "return_mean",
    "normalized_score_mean",
    "crash_rate",
    "success_rate",
    "pct_optimal",
)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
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
RESULT_FILES = ("results.md", "results.csv", "trials.csv", "results.png")


# --- the sweep file --------------------------------------------------------------------------


@dataclass(frozen=True)
class Dimension:
    key: str
    kind: str  # grid | choice | uniform | loguniform
    values: tuple[Any, ...] = ()  # grid, choice
    low: float | None = None  # uniform, loguniform
    high: float | None = None
    title: str | None = None

    @property
    def discrete(self) -> bool:
        return self.kind in ("grid", "choice")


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
    def rungs(self) -> list[int | None]:
        """Policy step budgets a trial reports at (ASHA); ``[None]``: one report at the end."""
        if not self.scheduler:
            return [None]
        return [int(x) for x in self.scheduler["rungs"]]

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
    from d2t2.config import config_root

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
    import yaml

    path = resolve_sweep_path(path_or_name)
    text = path.read_text()
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"{path}: not valid YAML ({first})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    where = str(path)
    unknown = sorted(set(raw) - TOP_LEVEL_KEYS)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(sorted(TOP_LEVEL_KEYS))})"
        )
    name = str(raw.get("name") or path.stem)
    if not _NAME.match(name):
        raise ConfigError(f"{where}: name {name!r} may hold only letters, digits, '_', '.', '-'")
    experiment = raw.get("experiment")
    if not isinstance(experiment, str) or not experiment:
        raise ConfigError(f"{where}: 'experiment' must name a base experiment (e.g. tailgate-d2t2)")
    fixed = _mapping(raw.get("fixed"), f"{where}: fixed")
    space_raw = raw.get("space")
    if not isinstance(space_raw, dict) or not space_raw:
        raise ConfigError(f"{where}: 'space' is empty; give at least one key to sweep")
    space = tuple(_dimension(str(k), v, where) for k, v in space_raw.items())
    for key in ("seed", *space_raw):
        if key == "seed" and ("seed" in space_raw or "seed" in fixed):
            raise ConfigError(f"{where}: set seeds with 'seeds: [0, 1, 2]', not as a config key")
    clash = sorted(set(fixed) & set(space_raw))
    if clash:
        raise ConfigError(f"{where}: {clash[0]!r} is both fixed and swept")
    design = str(raw.get("design", "grid"))
    if design not in DESIGNS:
        raise ConfigError(f"{where}: design {design!r} is unknown (designs: {', '.join(DESIGNS)})")
    centre: dict[str, Any] = {}
    if design == "one-factor":
        centre = _mapping(raw.get("centre"), f"{where}: centre")
        keys = [d.key for d in space]
        if sorted(centre) != sorted(keys):
            missing = sorted(set(keys) - set(centre)) or sorted(set(centre) - set(keys))
            raise ConfigError(
                f"{where}: a one-factor design needs 'centre' to give exactly the swept keys "
                f"(mismatch: {missing[0]!r})"
            )
        for dim in space:
            if dim.kind != "grid":
                raise ConfigError(
                    f"{where}: space.{dim.key}: a one-factor design sweeps grids only"
                )
    elif "centre" in raw:
        raise ConfigError(f"{where}: 'centre' only applies to design: one-factor")
    seeds = raw.get("seeds", [0])
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise ConfigError(f"{where}: 'seeds' must be a non-empty list of distinct integers")
    num_samples = _int(raw.get("num_samples", 1), f"{where}: num_samples", minimum=1)
    if design == "one-factor" and num_samples != 1:
        raise ConfigError(f"{where}: num_samples applies to sampled dimensions, not one-factor")
    metric = str(raw.get("metric", "return_mean"))
    _check_metric(metric, f"{where}: metric")
    mode = str(raw.get("mode", "max"))
    if mode not in ("max", "min"):
        raise ConfigError(f"{where}: mode must be 'max' or 'min', got {mode!r}")
    report = raw.get("report", [])
    if not isinstance(report, list):
        raise ConfigError(f"{where}: 'report' must be a list of metric names")
    for m in report:
        _check_metric(str(m), f"{where}: report")
    scheduler = _scheduler(raw.get("scheduler"), where)
    resources = _resources(raw.get("resources"), where)
    max_concurrent = raw.get("max_concurrent")
    if max_concurrent is not None:
        max_concurrent = _int(max_concurrent, f"{where}: max_concurrent", minimum=1)
    reference = raw.get("reference")
    if reference is not None:
        _check_reference(reference, space, where)
    spec = SweepSpec(
        name=name,
        path=path,
        text=text,
        experiment=experiment,
        description=str(raw.get("description") or ""),
        smoke=_bool(raw.get("smoke", False), f"{where}: smoke"),
        fixed=fixed,
        space=space,
        design=design,
        centre=centre,
        seeds=tuple(seeds),
        num_samples=num_samples,
        metric=metric,
        mode=mode,
        report=tuple(str(m) for m in report),
        scheduler=scheduler,
        resources=resources,
        max_concurrent=max_concurrent,
        max_failures=_int(raw.get("max_failures", 1), f"{where}: max_failures", minimum=0),
        register=_bool(raw.get("register", False), f"{where}: register"),
        reference=reference,
    )
    if scheduler and spec.trial_count() == 1:
        raise ConfigError(f"{where}: an ASHA scheduler needs more than one trial")
    check_points(spec)
    return spec


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping of config keys to values")
    return {str(k): v for k, v in value.items()}


def _int(value: Any, where: str, minimum: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{where}: expected an integer >= {minimum}, got {value!r}")
    return value


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    return value


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _dimension(key: str, node: Any, where: str) -> Dimension:
    here = f"{where}: space.{key}"
    if isinstance(node, list):  # shorthand: a bare list is a grid
        node = {"grid": node}
    if not isinstance(node, dict):
        raise ConfigError(
            f"{here}: expected one of {', '.join(DIMENSION_KINDS)}, e.g. grid: [1, 2]"
        )
    kinds = [k for k in node if k in DIMENSION_KINDS]
    extra = sorted(set(node) - set(DIMENSION_KINDS) - {"title"})
    if len(kinds) != 1 or extra:
        raise ConfigError(
            f"{here}: give exactly one of {', '.join(DIMENSION_KINDS)} (and optionally title)"
        )
    kind = kinds[0]
    value = node[kind]
    title = None if node.get("title") is None else str(node["title"])
    if kind in ("grid", "choice"):
        if not isinstance(value, list) or not value:
            raise ConfigError(f"{here}: {kind} needs a non-empty list of values")
        if any(isinstance(v, dict | list) for v in value):
            raise ConfigError(f"{here}: {kind} values must be scalars")
        if len({json.dumps(v) for v in value}) != len(value):
            raise ConfigError(f"{here}: {kind} lists a value twice")
        return Dimension(key, kind, tuple(value), title=title)
    if not isinstance(value, list) or len(value) != 2 or not all(_number(v) for v in value):
        raise ConfigError(f"{here}: {kind} needs [low, high] numbers")
    low, high = float(value[0]), float(value[1])
    if not low < high:
        raise ConfigError(f"{here}: {kind} needs low < high, got [{low}, {high}]")
    if kind == "loguniform" and low <= 0:
        raise ConfigError(f"{here}: loguniform needs low > 0, got {low}")
    return Dimension(key, kind, low=low, high=high, title=title)


def _check_metric(metric: str, where: str) -> None:
    if metric not in KNOWN_METRICS and not metric.endswith("_rate"):
        raise ConfigError(
            f"{where}: {metric!r} is not an evaluation metric ({', '.join(sorted(KNOWN_METRICS))}, "
            "or an outcome *_rate)"
        )


def _scheduler(node: Any, where: str) -> dict[str, Any] | None:
    if node is None:
        return None
    here = f"{where}: scheduler"
    if not isinstance(node, dict) or node.get("type") != "asha":
        raise ConfigError(f"{here}: expected a mapping with type: asha")
    extra = sorted(set(node) - {"type", "rungs", "grace_period", "reduction_factor"})
    if extra:
        raise ConfigError(
            f"{here}: unknown key {extra[0]!r} (type, rungs, grace_period, reduction_factor)"
        )
    rungs = node.get("rungs")
    if (
        not isinstance(rungs, list)
        or len(rungs) < 2
        or not all(isinstance(r, int) and not isinstance(r, bool) and r > 0 for r in rungs)
        or sorted(set(rungs)) != rungs
    ):
        raise ConfigError(
            f"{here}: 'rungs' must list >= 2 increasing policy step budgets, e.g. [250, 500, 1000]"
        )
    grace = _int(node.get("grace_period", 1), f"{here}.grace_period", minimum=1)
    factor = node.get("reduction_factor", 2)
    if not _number(factor) or factor <= 1:
        raise ConfigError(f"{here}: reduction_factor must be a number > 1, got {factor!r}")
    return {"type": "asha", "rungs": rungs, "grace_period": grace, "reduction_factor": factor}


def _resources(node: Any, where: str) -> dict[str, float]:
    if node is None:
        return {"cpu": 1.0}
    if not isinstance(node, dict) or not node:
        raise ConfigError(f"{where}: resources must map cpu/gpu to numbers, e.g. {{cpu: 1}}")
    out = {}
    for key, value in node.items():
        if key not in ("cpu", "gpu"):
            raise ConfigError(f"{where}: resources.{key}: only cpu and gpu can be requested")
        if not _number(value) or value < 0 or (key == "cpu" and value <= 0):
            raise ConfigError(f"{where}: resources.{key} must be a positive number, got {value!r}")
        out[str(key)] = float(value)
    out.setdefault("cpu", 1.0)
    return out


def _check_reference(node: Any, space: Sequence[Dimension], where: str) -> None:
    here = f"{where}: reference"
    if not isinstance(node, dict) or not isinstance(node.get("values"), dict):
        raise ConfigError(f"{here}: expected label and values: {{KEY: {{VALUE: [mean, se]}}}}")
    keys = {d.key for d in space}
    for key, table in node["values"].items():
        if key not in keys or not isinstance(table, dict):
            raise ConfigError(f"{here}.values.{key}: not a swept key with a VALUE: [mean, se] map")
        for cell in table.values():
            if not (isinstance(cell, list) and len(cell) == 2 and all(_number(x) for x in cell)):
                raise ConfigError(f"{here}.values.{key}: cells must be [mean, se], got {cell!r}")


def check_points(spec: SweepSpec) -> None:
    """Compose the experiment at the points a trial can take (every value of every key, or every
    point when there are few), so an unknown key or a bad value fails now, not inside Ray."""
    from d2t2.config import load_experiment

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
            cfg = load_experiment(spec.experiment, {**base, **point})
        except ConfigError as err:
            swept = ", ".join(f"{k}={v}" for k, v in point.items())
            raise ConfigError(f"{spec.path}: space point ({swept}): {err}") from None
        _check_heads(cfg, spec.path, point)


def _check_heads(cfg, path: Path, point: dict[str, Any]) -> None:
    """A transformer's width must split evenly over its attention heads."""
    from d2t2.config import METHODS

    for stage_name in METHODS[cfg.method]:
        params = cfg.stages[stage_name].params
        if "n_embd" in params and "n_head" in params and params.n_embd % params.n_head:
            swept = ", ".join(f"{k}={v}" for k, v in point.items())
            raise ConfigError(
                f"{path}: space point ({swept}): stages.{stage_name}.params.n_embd="
                f"{params.n_embd} is not divisible by n_head={params.n_head}; set n_embd to a "
                "multiple of every n_head in 'fixed'"
            )


# --- Ray Tune --------------------------------------------------------------------------------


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
    """One trial: the pipeline at the point's overrides (one run per ASHA rung), reported."""
    os.environ.update(context["env"])
    os.chdir(context["cwd"])
    import torch
    from ray import tune

    from d2t2 import tracking
    from d2t2.pipeline import run_pipeline

    torch.set_num_threads(1)
    trial_id = tune.get_context().get_trial_id() or "local"
    point = dict(config["params"])
    seed = int(config["seed"])
    overrides = {**context["fixed"], **point, "seed": seed}
    rungs = context["rungs"]
    shown = {**point, "seed": seed}
    try:
        for rung, budget in enumerate(rungs):
            pairs = dict(overrides)
            if budget is not None:
                pairs["stages.policy.trainer.max_steps"] = budget
            last = rung == len(rungs) - 1
            result = run_pipeline(
                context["experiment"],
                pairs,
                smoke=context["smoke"],
                progress=False,
                evaluate=True,
                register=context["register"] and last,
            )
            run_id = result.tracking.run_id if result.tracking else None
            if run_id:
                tracking.adopt_trial_run(
                    context["parent_run_id"], run_id, context["name"], trial_id, shown
                )
            metrics = {k: float(v) for k, v in result.evaluation.metrics.items()}
            cached = sum(1 for s in result.stages.values() if s.cached)
            report = {**metrics, "rung": rung, "stages_cached": cached}
            if budget is not None:
                report["policy_steps"] = budget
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
    from d2t2.pipeline import d2t2_home

    return d2t2_home() / "sweeps" / spec.name


def ray_dir(spec: SweepSpec) -> Path:
    from d2t2.pipeline import d2t2_home

    return d2t2_home() / "ray_results" / spec.name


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
    from d2t2.pipeline import d2t2_home

    started = time.monotonic()
    home = d2t2_home()
    storage = home / "ray_results"
    experiment_dir = storage / spec.name
    state_file = sweep_dir(spec) / "state.json"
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
    elif experiment_dir.exists() or state_file.exists():
        if not fresh:
            raise ConfigError(
                f"sweep {spec.name!r} already ran (results in {experiment_dir}); pass --resume to "
                "continue it or --fresh to start over (finished stages stay cached)"
            )
        shutil.rmtree(experiment_dir, ignore_errors=True)
        shutil.rmtree(sweep_dir(spec), ignore_errors=True)
    tracking.check_reachable()  # before Ray and before any trial

    if resume:
        parent_run_id = state["parent_run_id"]
        tracking.reopen_run(parent_run_id)
        elapsed_before = float(state.get("elapsed_s", 0.0))
    else:
        settings = {
            "experiment": spec.experiment,
            "design": spec.design,
            "seeds": list(spec.seeds),
            "metric": spec.metric,
            "mode": spec.mode,
            "smoke": spec.smoke,
            "space": {d.key: list(d.values) or [d.kind, d.low, d.high] for d in spec.space},
            **{f"fixed.{k}": v for k, v in spec.fixed.items()},
        }
        parent_run_id = tracking.start_sweep_run(spec.name, settings, spec.text)
        elapsed_before = 0.0
        state_file.parent.mkdir(parents=True, exist_ok=True)
        state = {"parent_run_id": parent_run_id, "digest": spec.digest, "path": str(spec.path)}
        state_file.write_text(json.dumps(state, indent=2))

    owns_ray = _start_ray(address)
    interrupted = False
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
    elapsed = elapsed_before + time.monotonic() - started
    state["elapsed_s"] = elapsed
    state_file.write_text(json.dumps(state, indent=2))
    markdown, files = write_results(spec, rows, sweep_dir(spec), elapsed)
    finished = [r for r in rows if r["status"] == "TERMINATED"]
    summary = {"trials": float(len(rows)), "trials_finished": float(len(finished))}
    summary["trials_failed"] = float(sum(r["status"] == "ERROR" for r in rows))
    summary["elapsed_s"] = elapsed
    best = best_point(spec, rows)
    if best is not None:
        summary[f"best_{spec.metric}"] = best[1]
    tracking.finish_sweep_run(
        parent_run_id, summary, list(files.values()), "KILLED" if interrupted else "FINISHED"
    )
    return SweepOutcome(spec, rows, markdown, files, parent_run_id, elapsed, interrupted)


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
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    return True


def _fit(spec, experiment_dir: Path, parent_run_id: str, resume: bool, max_concurrent, echo):
    from ray import tune

    from d2t2.config import config_root
    from d2t2.pipeline import d2t2_home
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
                max_t=len(spec.rungs),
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
        }
        complete = status == "TERMINATED" and metrics.get("rung", 0) == len(spec.rungs) - 1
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


# --- results ---------------------------------------------------------------------------------


def mean_se(values: Sequence[float]) -> tuple[float, float, int]:
    n = len(values)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(values) / n
    if n == 1:
        return mean, math.nan, 1
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n), n


def _fmt(mean: float, se: float, n: int) -> str:
    if n == 0:
        return "-"
    if math.isnan(se):
        return f"{mean:.3f} (n=1)"
    return f"{mean:.3f} ± {se:.3f}"


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
        except (TypeError, ValueError):
            return False
    return a == b


@dataclass
class Table:
    """One results table: ``columns`` (values of ``key``) x ``rows`` (metrics or a 2nd key)."""

    title: str
    key: str
    columns: list[Any]
    cells: dict[tuple[str, Any], tuple[float, float, int]]  # (row label, column) -> mean, se, n
    row_labels: list[str]
    reference: dict[Any, tuple[float, float]] = field(default_factory=dict)
    reference_label: str = ""


def _metrics_to_show(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[str]:
    present = {k.removeprefix("m.") for r in rows for k in r if k.startswith("m.")}
    shown = [spec.metric, *[m for m in spec.report if m != spec.metric]]
    if not spec.report:
        shown += [m for m in DEFAULT_REPORT if m != spec.metric and m in present]
    return [m for m in shown if m in present] or [spec.metric]


def build_tables(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[Table]:
    done = [r for r in rows if r["complete"]]
    metrics = _metrics_to_show(spec, rows)
    reference = (spec.reference or {}).get("values", {})
    ref_label = str((spec.reference or {}).get("label", "reference"))
    tables = []

    def factor_table(dim: Dimension, members: Callable[[dict[str, Any]], bool]) -> Table:
        cells = {}
        for value in dim.values:
            group = [r for r in done if members(r) and _same(r[dim.key], value)]
            for m in metrics:
                vals = [r[f"m.{m}"] for r in group if f"m.{m}" in r]
                cells[(m, value)] = mean_se(vals)
        ref = {}
        for value, cell in (reference.get(dim.key) or {}).items():
            match = [v for v in dim.values if _same(v, value)]
            if match:
                ref[match[0]] = (float(cell[0]), float(cell[1]))
        return Table(
            dim.title or dim.key, dim.key, list(dim.values), cells, metrics, ref, ref_label
        )

    if spec.design == "one-factor":
        for dim in spec.space:
            others = [k for k in spec.keys if k != dim.key]
            tables.append(
                factor_table(
                    dim, lambda r, others=others: all(_same(r[k], spec.centre[k]) for k in others)
                )
            )
        return tables
    discrete = all(d.discrete for d in spec.space)
    if discrete and len(spec.space) == 1:
        return [factor_table(spec.space[0], lambda r: True)]
    if discrete and len(spec.space) == 2:
        row_dim, col_dim = spec.space
        cells = {}
        for rv in row_dim.values:
            for cv in col_dim.values:
                group = [r for r in done if _same(r[row_dim.key], rv) and _same(r[col_dim.key], cv)]
                vals = [r[f"m.{spec.metric}"] for r in group if f"m.{spec.metric}" in r]
                cells[(_label(rv), cv)] = mean_se(vals)
        title = (
            f"{spec.metric}: {row_dim.title or row_dim.key} (rows) x {col_dim.title or col_dim.key}"
        )
        return [
            Table(
                title, col_dim.key, list(col_dim.values), cells, [_label(v) for v in row_dim.values]
            )
        ]
    # Sampled or many keys: one column per distinct point.
    points: list[dict[str, Any]] = []
    for r in done:
        p = {k: r[k] for k in spec.keys}
        if not any(all(_same(p[k], q[k]) for k in spec.keys) for q in points):
            points.append(p)
    labels = [
        ", ".join(f"{k.rsplit('.', 1)[-1]}={_label(p[k])}" for k in spec.keys) for p in points
    ]
    cells = {}
    for label, p in zip(labels, points, strict=True):
        group = [r for r in done if all(_same(r[k], p[k]) for k in spec.keys)]
        for m in metrics:
            cells[(m, label)] = mean_se([r[f"m.{m}"] for r in group if f"m.{m}" in r])
    return [Table("points", "point", labels, cells, metrics)]


def best_point(spec: SweepSpec, rows: list[dict[str, Any]]) -> tuple[dict[str, Any], float] | None:
    """The point with the best mean metric over its seeds."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["complete"] and f"m.{spec.metric}" in r:
            groups.setdefault(json.dumps({k: r[k] for k in spec.keys}, sort_keys=True), []).append(
                r
            )
    if not groups:
        return None
    scored = [
        (json.loads(k), mean_se([r[f"m.{spec.metric}"] for r in g])[0]) for k, g in groups.items()
    ]
    return (max if spec.mode == "max" else min)(scored, key=lambda x: x[1])


def render_markdown(
    spec: SweepSpec, tables: list[Table], rows: list[dict[str, Any]], elapsed: float
) -> str:
    seeds = len(spec.seeds)
    lines = [f"## Sweep `{spec.name}`: {spec.experiment}" + (" (smoke)" if spec.smoke else ""), ""]
    if spec.description:
        lines += [spec.description.strip(), ""]
    finished = sum(r["status"] == "TERMINATED" for r in rows)
    failed = [r for r in rows if r["status"] == "ERROR"]
    lines.append(
        f"Ours: mean ± s.e. over {seeds} seed(s) (s.e. = std, ddof 1, / sqrt(n)); {finished} of "
        f"{max(len(rows), spec.trial_count())} trials finished, {len(failed)} failed; wall time {elapsed / 60:.1f} min."
    )
    lines.append("")
    for table in tables:
        header = ["Metric", *[_label(c) for c in table.columns]]
        lines += [f"### {table.title}", "", "| " + " | ".join(header) + " |"]
        lines.append("| " + " | ".join("---" for _ in header) + " |")
        for label in table.row_labels:
            cells = [
                _fmt(*table.cells.get((label, c), (math.nan, math.nan, 0))) for c in table.columns
            ]
            lines.append(f"| {label} (ours) | " + " | ".join(cells) + " |")
        if table.reference:
            cells = [
                f"{table.reference[c][0]:.2f} ± {table.reference[c][1]:.3g}"
                if c in table.reference
                else "-"
                for c in table.columns
            ]
            lines.append(f"| {table.reference_label} | " + " | ".join(cells) + " |")
        lines.append("")
    best = best_point(spec, rows)
    if best is not None:
        shown = ", ".join(f"{k}={_label(v)}" for k, v in best[0].items())
        lines += [f"Best {spec.metric} ({spec.mode}): {best[1]:.3f} at {shown}.", ""]
    for r in failed:
        point = ", ".join(f"{k}={_label(r[k])}" for k in spec.keys)
        lines.append(f"- trial {r['trial_id']} ({point}, seed {r['seed']}) failed: {r['error']}")
    if failed:
        lines.append("")
    return "\n".join(lines)


def write_results(
    spec: SweepSpec, rows: list[dict[str, Any]], out: Path, elapsed: float
) -> tuple[str, dict[str, Path]]:
    """``results.md``, ``results.csv`` (long form), ``trials.csv`` and ``results.png``."""
    out.mkdir(parents=True, exist_ok=True)
    tables = build_tables(spec, rows)
    markdown = render_markdown(spec, tables, rows, elapsed)
    files = {"results.md": out / "results.md"}
    files["results.md"].write_text(markdown)
    files["results.csv"] = out / "results.csv"
    with files["results.csv"].open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["table", "key", "value", "row", "mean", "se", "n", "source"])
        for t in tables:
            for (label, column), (mean, se, n) in t.cells.items():
                writer.writerow([t.title, t.key, _label(column), label, mean, se, n, "ours"])
            for column, (mean, se) in t.reference.items():
                writer.writerow(
                    [t.title, t.key, _label(column), spec.metric, mean, se, "", t.reference_label]
                )
    files["trials.csv"] = out / "trials.csv"
    names = sorted({k for r in rows for k in r})
    with files["trials.csv"].open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    files["results.png"] = out / "results.png"
    plot_tables(spec, tables, files["results.png"])
    return markdown, files


def plot_tables(spec: SweepSpec, tables: list[Table], path: Path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.2 * len(tables), 3.2), layout="constrained")
    for i, table in enumerate(tables):
        axes = figure.add_subplot(1, len(tables), i + 1)
        x = list(range(len(table.columns)))
        series = [spec.metric] if spec.metric in table.row_labels else table.row_labels
        for label in series:
            cells = [table.cells.get((label, c), (math.nan, math.nan, 0)) for c in table.columns]
            axes.errorbar(
                x,
                [c[0] for c in cells],
                yerr=[0.0 if math.isnan(c[1]) else c[1] for c in cells],
                marker="o",
                capsize=3,
                label=f"{label} (ours)",
            )
        if table.reference:
            ref = [table.reference.get(c, (math.nan, math.nan)) for c in table.columns]
            axes.errorbar(
                x,
                [r[0] for r in ref],
                yerr=[0.0 if math.isnan(r[1]) else r[1] for r in ref],
                marker="s",
                capsize=3,
                linestyle="--",
                label=table.reference_label,
            )
        axes.set_xticks(
            x,
            [_label(c) for c in table.columns],
            fontsize=7,
            rotation=30 if table.key == "point" else 0,
        )
        axes.set_title(table.title, fontsize=9)
        axes.set_ylabel(spec.metric, fontsize=8)
        axes.legend(fontsize=6)
    figure.savefig(path, dpi=110)
