"""The config schemas: validated dataclasses for experiments and sweep files.

Every schema follows one contract: OmegaConf merges YAML and overrides onto it (unknown keys and
wrong types are caught there), :func:`d2t2.config.load` turns the result into these dataclasses,
and each one's ``problems()`` returns ``{key: what is wrong}`` for values that are of the right
type but out of range. The loader reports the first problem as one
:class:`~d2t2.errors.ConfigError` line naming the full key and the file, before any dataset is
made or any stage trained. What crosses module boundaries after loading are these objects, not
dicts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from d2t2.errors import ConfigError
from d2t2.home import NAME_PATTERN

MISSING = "???"
SAMPLING_MODES = ("steps", "episodes")
PRECISIONS = ("32-true", "32", "bf16-mixed", "16-mixed", "64-true")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _name_problem(value: str | None) -> str | None:
    if value is None or (NAME_PATTERN.match(value) and value not in (".", "..")):
        return None
    return "must be a name of letters, digits, '.', '_' and '-' (no path separators)"


def nested(prefix: str, problems: dict[str, str]) -> dict[str, str]:
    return {f"{prefix}.{k}": v for k, v in problems.items()}


# --- experiments -----------------------------------------------------------------------------


@dataclass
class EnvConfig:
    """The environment policies are evaluated on."""

    id: str = MISSING
    kwargs: dict[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None

    def problems(self) -> dict[str, str]:
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            return {"max_episode_steps": f"must be >= 1, got {self.max_episode_steps}"}
        return {}


@dataclass
class DataConfig:
    """A dataset (``source`` id or path, or a ``recipe`` that makes it) and how windows of it are
    sampled. ``context_length`` is the one window length K: the guidance model and the policy
    both take it from here (stage params cannot set their own)."""

    source: str | None = None
    recipe: str | None = None
    recipe_params: dict[str, Any] = field(default_factory=dict)
    episodes: int | None = None
    seed: int = 0
    context_length: int = 20
    batch_size: int = 64
    val_fraction: float = 0.1
    sampling: str = "steps"
    batches_per_epoch: int = 500

    def problems(self) -> dict[str, str]:
        out = {}
        if self.source is None and self.recipe is None:
            out["source"] = "needs a 'source' (dataset id or .npz) or a 'recipe'"
        if self.episodes is not None and self.episodes < 1:
            out["episodes"] = f"must be >= 1, got {self.episodes}"
        if problem := seed_problem(self.seed):
            out["seed"] = problem
        if self.context_length < 1:
            out["context_length"] = f"must be >= 1, got {self.context_length}"
        if self.batch_size < 1:
            out["batch_size"] = f"must be >= 1, got {self.batch_size}"
        if not 0.0 <= self.val_fraction < 1.0:
            out["val_fraction"] = f"must be in [0, 1), got {self.val_fraction}"
        if self.sampling not in SAMPLING_MODES:
            out["sampling"] = f"must be one of {SAMPLING_MODES}, got {self.sampling!r}"
        if self.batches_per_epoch < 1:
            out["batches_per_epoch"] = f"must be >= 1, got {self.batches_per_epoch}"
        return out


#: numpy's and Lightning's seeds are 32-bit unsigned
MAX_SEED = 2**32 - 1


def seed_problem(seed: int) -> str | None:
    if not 0 <= seed <= MAX_SEED:
        return f"must be in [0, {MAX_SEED}], got {seed}"
    return None


@dataclass
class TrainerConfig:
    """The Lightning Trainer settings a stage may set (a deliberately small, safe subset)."""

    max_steps: int = 1000
    val_check_interval: int | None = None
    gradient_clip_val: float | None = 1.0
    accelerator: str = "auto"
    devices: Any = 1
    precision: str = "32-true"
    log_every_n_steps: int = 50
    #: the weights the stage ends with are an exponential moving average of its training
    #: steps' with this decay (Lightning's EMAWeightAveraging, averaged after every step);
    #: null: the last step's
    ema_decay: float | None = None

    def problems(self) -> dict[str, str]:
        out = {}
        if self.max_steps < 1:
            out["max_steps"] = f"must be >= 1, got {self.max_steps}"
        if self.val_check_interval is not None and self.val_check_interval < 1:
            out["val_check_interval"] = f"must be >= 1 (or null), got {self.val_check_interval}"
        if self.gradient_clip_val is not None and not self.gradient_clip_val >= 0:
            out["gradient_clip_val"] = f"must be >= 0 (or null), got {self.gradient_clip_val}"
        if self.precision not in PRECISIONS:
            out["precision"] = f"must be one of {PRECISIONS}, got {self.precision!r}"
        if self.log_every_n_steps < 1:
            out["log_every_n_steps"] = f"must be >= 1, got {self.log_every_n_steps}"
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            out["ema_decay"] = f"must be in (0, 1) (or null for none), got {self.ema_decay}"
        if self.devices != 1:
            # a second device makes Lightning start DDP workers that rerun the whole command
            # and wait on the stage lock the first process holds
            out["devices"] = (
                f"d2t2 run trains each stage on one device, got {self.devices!r}; train one "
                "stage on several with `d2t2 fit --config STAGE_DIR/fit.yaml --trainer.devices N`"
                ", or run trials in parallel with `d2t2 sweep --address` on a Ray cluster"
            )
        return out


@dataclass
class StageConfig:
    """One stage: its kind (a name in the stage registry), constructor params and budget.
    ``params`` are checked against the stage class (names, types and ranges) by the loader."""

    kind: str = MISSING
    params: dict[str, Any] = field(default_factory=dict)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    #: this stage's training batches, when not ``data.batch_size`` (IQL's transitions are cheap
    #: beside the transformers' windows)
    batch_size: int | None = None

    def problems(self) -> dict[str, str]:
        out = nested("trainer", self.trainer.problems())
        if self.batch_size is not None and self.batch_size < 1:
            out["batch_size"] = f"must be >= 1 (or null for data.batch_size), got {self.batch_size}"
        return out


@dataclass
class EvaluationConfig:
    episodes: int = 100
    num_envs: int = 10
    seed: int = 10_000
    rtg_targets: list[float] = field(default_factory=list)  # DT(t)'s grid; empty = none

    def problems(self) -> dict[str, str]:
        out = {}
        if self.episodes < 1:
            out["episodes"] = f"must be >= 1, got {self.episodes}"
        if self.num_envs < 1:
            out["num_envs"] = f"must be >= 1, got {self.num_envs}"
        if problem := seed_problem(self.seed):
            out["seed"] = problem
        if not all(_number(x) for x in self.rtg_targets):
            out["rtg_targets"] = "must be finite numbers"
        return out


ACTOR_SELECTS = ("q", "argmax")
#: the critic scores (codes x proposals) actions per env and step: a bound on that forward
MAX_PROPOSALS = 1024


@dataclass
class ActorConfig:
    """How ours' steering actor acts (:class:`d2t2.actors.SteeringActor`,
    docs/methods.md): evaluation settings, not training ones - no stage reads them, so changing
    one re-evaluates a trained pipeline without retraining anything. Other methods ignore them.

    ``select``: ``q`` (the critic picks among the candidate codes) or ``argmax`` (the most
    probable code); ``min_prob``: a code is a candidate from this probability under g_zeta (the
    most probable always is). 0.2 since issue 31 (0.05 before): on PointMaze the critic's
    ranking of the codes g_zeta finds unlikely is what it gets wrong (umaze without the VAE
    94.2 at 0.05, 95.7 at 0.2, 86.4 at 0.01), and FrozenLake, gambling and Tailgate score the
    same at both (docs/methods.md, "Which codes are candidates"); ``action_min_prob``:
    discrete actions, the critic picks among the actions the guided policy gives at least this
    (0: every action, 1: its greedy one only);
    ``twin_margin``: discrete actions, each Q (the critics' mean less their std) gets a band of
    this many times the critics' spread on it (twice their std: |Q_1 - Q_2| for two), and an
    action other than the guided policy's greedy one is taken only if its lower bound beats the
    greedy action's upper bound (the critic goes beyond the policy where the data pins Q down;
    issue 30, docs/methods.md). 0.5 with ours' five critics: an alternative's mean less two
    std must beat the pick's mean (issue 31, docs/methods.md, "A band from five critics");
    ``q_margin``: the critic overrides the policy's own pick only by more than this (the
    return's units);
    ``proposals``: continuous actions with the policy's Gaussian head, the critic picks among
    the head's mean and this many proposals per candidate code (issue 31; 0: the mean only);
    ``proposal_floor``: they lie where the head's log-likelihood is at most this far below its
    mode's (nats: 0.5 is one standard deviation, 2 two) - the analogue of ``action_min_prob``;
    ``twin_margin`` bands them as it does discrete actions, the mean taking the greedy action's
    place. 0.5 from the screen of docs/methods.md ("Continuous actions: propose, then pick"):
    level with 1-2 on Tailgate, where the critic's pick is what keeps the car off the lead, and
    3 points below the mean alone on PointMaze, where picks further out are exploited (smaller
    floors lose less there and more on Tailgate). Tailgate's experiment sets 0.06 since its
    policies end averaged (issue 31; docs/methods.md, "The proposals' floor with averaged
    policies"): with those, picks further out crash more than BC at d_mark 50;
    ``value_actor_floor``: continuous actions with the Gaussian head, the value stage's own
    actor's action (IQL's) joins each candidate code's proposals, pulled in onto at most this
    many nats below the head's mode (2: two standard deviations); 0, the default, leaves it
    out, and so does ``proposals`` 0 (the mean only). PointMaze's experiment sets 2 (issue 31;
    docs/methods.md, "IQL's action among PointMaze's proposals"): there ours was ~1 point below
    IQL's actor on umaze without it. Tailgate leaves it out: at 2 its d_mark 50 crashed 0.8-2.0
    points more at the policy budgets screened (500, 2000, 3000), and IQL's action unpulled
    crashes twice as often there."""

    select: str = "q"
    min_prob: float = 0.2
    action_min_prob: float = 0.0
    q_margin: float = 0.0
    twin_margin: float = 0.5
    proposals: int = 16
    proposal_floor: float = 0.5
    value_actor_floor: float = 0.0

    def problems(self) -> dict[str, str]:
        out = {}
        if self.select not in ACTOR_SELECTS:
            out["select"] = f"must be one of {', '.join(ACTOR_SELECTS)}, got {self.select!r}"
        for name in ("min_prob", "action_min_prob"):
            value = getattr(self, name)
            if not (_number(value) and 0.0 <= value <= 1.0):
                out[name] = f"must be in [0, 1], got {value!r}"
        for name in ("q_margin", "twin_margin", "proposal_floor", "value_actor_floor"):
            value = getattr(self, name)
            if not (_number(value) and value >= 0.0):
                out[name] = f"must be >= 0, got {value!r}"
        proposals = self.proposals
        if not (isinstance(proposals, int) and not isinstance(proposals, bool)) or not (
            0 <= proposals <= MAX_PROPOSALS
        ):
            out["proposals"] = f"must be an integer in [0, {MAX_PROPOSALS}], got {proposals!r}"
        return out

    def with_overrides(self, overrides: Mapping[str, Any], where: str = "actor") -> ActorConfig:
        """These settings with ``overrides`` (``{name: value}``, from a bundle's manifest or a
        command line) applied and checked; raises :class:`~d2t2.errors.ConfigError` naming
        ``where.<name>`` for an unknown name or a bad value."""
        names = [f.name for f in fields(self)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise ConfigError(
                f"{where}.{unknown[0]}: not an actor setting (one of {', '.join(names)})"
            )
        merged = ActorConfig(**{**asdict(self), **overrides})
        problems = merged.problems()
        if problems:
            key, problem = next(iter(problems.items()))
            raise ConfigError(f"{where}.{key}: {problem}")
        return merged


@dataclass
class ExperimentConfig:
    """A whole pipeline run: ``method`` (a record of :mod:`d2t2.methods`) decides which
    stages train and what the policy is conditioned on."""

    method: str = "d2t2"
    seed: int = 0
    #: eq. 4's discount for the steering targets G_t (not IQL's TD discount, which is
    #: ``stages.value.params.gamma``)
    steering_gamma: float = 0.85
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    stages: dict[str, StageConfig] = field(default_factory=dict)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    registered_model_name: str | None = None
    description: str = ""
    #: The named model-size and budget profile: ``default`` (what the experiment's file sets:
    #: the configuration docs/results.md measures) or a name under ``sizes``, whose dotted keys
    #: are applied over the file before the command line's overrides (``size=paper``).
    size: str = "default"
    #: ``{profile: {dotted key: value}}``, e.g. ``paper: {stages.policy.params.n_layer: 3}``
    sizes: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: Intra-op threads for training. The stages' models are small: on a 2-core machine one
    #: thread is faster than two (a second thread mostly adds contention); raise it for large
    #: policies on many cores.
    torch_threads: int = 1
    #: ``auto`` (bf16 mixed precision for the transformer stages where the hardware multiplies
    #: bf16 natively, else fp32), ``bf16`` or ``fp32``; the run records what it resolved to
    #: (d2t2.hardware, docs/benchmarks.md "Precision")
    precision: str = "auto"

    def problems(self) -> dict[str, str]:
        out: dict[str, str] = {}
        if self.precision not in ("auto", "bf16", "fp32"):
            out["precision"] = f"must be one of auto, bf16, fp32, got {self.precision!r}"
        if problem := seed_problem(self.seed):
            out["seed"] = problem
        if not 0.0 < self.steering_gamma <= 1.0:
            out["steering_gamma"] = f"must be in (0, 1], got {self.steering_gamma}"
        if self.torch_threads < 1:
            out["torch_threads"] = f"must be >= 1, got {self.torch_threads}"
        name_problem = _name_problem(self.registered_model_name)
        if name_problem:
            out["registered_model_name"] = name_problem
        out.update(nested("env", self.env.problems()))
        out.update(nested("data", self.data.problems()))
        for name, stage in self.stages.items():
            out.update(nested(f"stages.{name}", stage.problems()))
        out.update(nested("evaluation", self.evaluation.problems()))
        out.update(nested("actor", self.actor.problems()))
        return out


# --- sweep files -----------------------------------------------------------------------------

DESIGNS = ("grid", "one-factor")
DIMENSION_KINDS = ("grid", "choice", "uniform", "loguniform")


@dataclass
class SchedulerConfig:
    """ASHA over policy step budgets: a trial's policy trains once, with an evaluation reported
    at each rung (docs/sweeps.md)."""

    type: str = "asha"
    rungs: list[int] = field(default_factory=list)
    grace_period: int = 1
    reduction_factor: float = 2.0

    def problems(self) -> dict[str, str]:
        out = {}
        if self.type != "asha":
            out["type"] = f"only 'asha' is supported, got {self.type!r}"
        if (
            len(self.rungs) < 2
            or any(r < 1 for r in self.rungs)
            or self.rungs != sorted(set(self.rungs))
        ):
            out["rungs"] = "must list >= 2 increasing policy step budgets, e.g. [250, 500, 1000]"
        if self.grace_period < 1:
            out["grace_period"] = f"must be >= 1, got {self.grace_period}"
        if not self.reduction_factor > 1:
            out["reduction_factor"] = f"must be > 1, got {self.reduction_factor}"
        return out


@dataclass(frozen=True)
class Dimension:
    """One swept config key (parsed from the file's ``space`` entry)."""

    key: str
    kind: str  # grid | choice | uniform | loguniform
    values: tuple[Any, ...] = ()  # grid, choice
    low: float | None = None  # uniform, loguniform
    high: float | None = None
    title: str | None = None

    @property
    def discrete(self) -> bool:
        return self.kind in ("grid", "choice")


def parse_dimension(key: str, node: Any) -> tuple[Dimension | None, str | None]:
    """A ``space`` entry (a bare list is a grid) -> (Dimension, None) or (None, problem)."""
    if isinstance(node, list):
        node = {"grid": node}
    if not isinstance(node, dict):
        return None, f"expected one of {', '.join(DIMENSION_KINDS)}, e.g. grid: [1, 2]"
    kinds = [k for k in node if k in DIMENSION_KINDS]
    extra = sorted(set(node) - set(DIMENSION_KINDS) - {"title"})
    if len(kinds) != 1 or extra:
        return None, f"give exactly one of {', '.join(DIMENSION_KINDS)} (and optionally title)"
    kind = kinds[0]
    value = node[kind]
    title = None if node.get("title") is None else str(node["title"])
    if kind in ("grid", "choice"):
        if not isinstance(value, list) or not value:
            return None, f"{kind} needs a non-empty list of values"
        if any(isinstance(v, dict | list) for v in value):
            return None, f"{kind} values must be scalars"
        if len({repr(v) for v in value}) != len(value):
            return None, f"{kind} lists a value twice"
        return Dimension(key, kind, tuple(value), title=title), None
    if not isinstance(value, list) or len(value) != 2 or not all(_number(v) for v in value):
        return None, f"{kind} needs [low, high] numbers"
    low, high = float(value[0]), float(value[1])
    if not low < high:
        return None, f"{kind} needs low < high, got [{low}, {high}]"
    if kind == "loguniform" and low <= 0:
        return None, f"loguniform needs low > 0, got {low}"
    return Dimension(key, kind, low=low, high=high, title=title), None


@dataclass
class SweepConfig:
    """A sweep file (``sweeps/*.yaml``, docs/sweeps.md)."""

    experiment: str = MISSING
    name: str | None = None
    description: str = ""
    smoke: bool = False
    fixed: dict[str, Any] = field(default_factory=dict)
    space: dict[str, Any] = field(default_factory=dict)
    design: str = "grid"
    centre: dict[str, Any] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    num_samples: int = 1
    metric: str = "return_mean"
    mode: str = "max"
    report: list[str] = field(default_factory=list)
    scheduler: SchedulerConfig | None = None
    resources: dict[str, float] = field(default_factory=lambda: {"cpu": 1.0})
    max_concurrent: int | None = None
    max_failures: int = 1
    register: bool = False
    reference: dict[str, Any] | None = None

    def dimensions(self) -> tuple[Dimension, ...]:
        """The parsed ``space`` (call after :meth:`problems` found nothing)."""
        return tuple(parse_dimension(k, v)[0] for k, v in self.space.items())  # type: ignore[misc]

    def problems(self) -> dict[str, str]:
        """Structure and ranges; the metric names are checked against the evaluation engine's
        list by :mod:`d2t2.sweep.spec`."""
        out: dict[str, str] = {}
        name_problem = _name_problem(self.name)
        if name_problem:
            out["name"] = name_problem
        if not self.space:
            out["space"] = "is empty; give at least one key to sweep"
        dims = []
        for key, node in self.space.items():
            dim, problem = parse_dimension(key, node)
            if problem:
                out[f"space.{key}"] = problem
            else:
                dims.append(dim)
        if "seed" in self.space or "seed" in self.fixed:
            out["seeds"] = "set seeds with 'seeds: [0, 1, 2]', not as a config key"
        clash = sorted(set(self.fixed) & set(self.space))
        if clash:
            out[f"space.{clash[0]}"] = "is both fixed and swept"
        if self.design not in DESIGNS:
            out["design"] = f"must be one of {', '.join(DESIGNS)}, got {self.design!r}"
        elif self.design == "one-factor":
            if sorted(self.centre) != sorted(self.space):
                odd = sorted(set(self.space) ^ set(self.centre))
                out["centre"] = (
                    "a one-factor design needs 'centre' to give exactly the swept keys "
                    f"(mismatch: {odd[0]!r})"
                )
            for dim in dims:
                if dim.kind != "grid":
                    out[f"space.{dim.key}"] = "a one-factor design sweeps grids only"
            if self.num_samples != 1:
                out["num_samples"] = "applies to sampled dimensions, not one-factor"
        elif self.centre:
            out["centre"] = "only applies to design: one-factor"
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            out["seeds"] = "must be a non-empty list of distinct integers >= 0"
        elif max(self.seeds) > MAX_SEED:
            out["seeds"] = seed_problem(max(self.seeds))
        if self.num_samples < 1:
            out["num_samples"] = f"must be >= 1, got {self.num_samples}"
        if self.mode not in ("max", "min"):
            out["mode"] = f"must be 'max' or 'min', got {self.mode!r}"
        if self.scheduler is not None:
            out.update(nested("scheduler", self.scheduler.problems()))
        for key, value in self.resources.items():
            if key not in ("cpu", "gpu"):
                out[f"resources.{key}"] = "only cpu and gpu can be requested"
            elif not (_number(value) and value >= 0 and (key != "cpu" or value > 0)):
                out[f"resources.{key}"] = f"must be a positive number, got {value!r}"
        if self.max_concurrent is not None and self.max_concurrent < 1:
            out["max_concurrent"] = f"must be >= 1, got {self.max_concurrent}"
        if self.max_failures < 0:
            out["max_failures"] = f"must be >= 0, got {self.max_failures}"
        if self.reference is not None:
            problem = _reference_problem(self.reference, set(self.space))
            if problem:
                out["reference"] = problem
        return out


def _reference_problem(node: dict[str, Any], keys: set[str]) -> str | None:
    values = node.get("values")
    if not isinstance(values, dict):
        return "expected label and values: {KEY: {VALUE: [mean, se]}}"
    for key, table in values.items():
        if key not in keys or not isinstance(table, dict):
            return f"values.{key}: not a swept key with a VALUE: [mean, se] map"
        for cell in table.values():
            if not (isinstance(cell, list) and len(cell) == 2 and all(_number(x) for x in cell)):
                return f"values.{key}: cells must be [mean, se], got {cell!r}"
    return None


SCHEMAS = {"env": EnvConfig, "data": DataConfig, "stage": StageConfig}

__all__ = [
    "DESIGNS",
    "DIMENSION_KINDS",
    "SCHEMAS",
    "DataConfig",
    "Dimension",
    "EnvConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "SchedulerConfig",
    "StageConfig",
    "SweepConfig",
    "TrainerConfig",
    "parse_dimension",
]
