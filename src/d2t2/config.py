"""The config registry: named YAML configs under ``conf/``, checked against dataclass schemas.

Kinds (one folder each): ``env`` (the evaluation environment), ``data`` (a dataset: a Minari id,
an ``.npz`` or a recipe, plus how windows are sampled), ``stage`` (one training stage's
hyperparameters and budget) and ``experiment`` (a whole pipeline: a method over an env, a dataset
and stages). An experiment names the others by file name and may ``extends:`` another experiment
(the per-task bases ``frozenlake``, ``tailgate``, ...), so the 24 ``TASK-METHOD`` experiments
differ from their task base in one or two lines.

Composition and ``key=value`` overrides go through OmegaConf structured configs, so an unknown
key, a wrong type or a missing required value is caught and reported as one
:class:`~d2t2.errors.ConfigError` naming the key and the file. Names map to classes through the
explicit registries in this module and in :mod:`d2t2.stages`: a config can never name an import
path.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import inspect
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from d2t2.errors import ConfigError

KINDS = ("env", "data", "stage", "experiment")
#: The methods of the paper and the stages each one trains, in order. ``relabel`` is not a
#: trained stage: it computes the steering-guidance targets of eq. 4 from the value stage.
METHODS: dict[str, tuple[str, ...]] = {
    "bc": ("policy",),
    "dt": ("policy",),
    "vdt": ("value", "policy"),
    "iql": ("value",),
    "d2t2-n": ("value", "guidance", "policy"),
    "d2t2": ("value", "guidance", "latent", "policy"),
}
#: The policy's conditioning token for each method (section 3.2; VDT from section 2.3).
METHOD_CONDITIONING = {
    "bc": "none",
    "dt": "rtg",
    "vdt": "value",
    "d2t2-n": "guidance",
    "d2t2": "latent",
}
#: The label column each method's policy is *trained* on, when it differs from the column its
#: conditioning reads at evaluation. VDT trains on Q(s_t, a_t) - the expected return of the
#: action taken, as RTG is its realised return - and is evaluated on V(s_t) (docs/methods.md:
#: conditioned on V(s_t) in training, which is a function of the state alone, the token carries
#: nothing about a_t and VDT would reduce to behaviour cloning).
METHOD_TRAINING_COLUMN = {"vdt": "q_value"}
STAGE_KINDS = ("value", "guidance", "latent", "policy")


# --- schemas ---------------------------------------------------------------------------------


@dataclass
class EnvConfig:
    """The environment policies are evaluated on."""

    id: str = "???"
    kwargs: dict[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None


@dataclass
class DataConfig:
    """A dataset (``source`` id or path, or a ``recipe`` that makes it) and its sampling."""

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


@dataclass
class StageConfig:
    """One stage: its kind (a name in the stage registry), constructor params and budget."""

    kind: str = "???"
    params: dict[str, Any] = field(default_factory=dict)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)


@dataclass
class EvaluationConfig:
    episodes: int = 100
    num_envs: int = 10
    seed: int = 10_000
    rtg_targets: list[float] = field(default_factory=list)  # DT(t)'s grid; empty = none


@dataclass
class ExperimentConfig:
    """A whole pipeline run: ``method`` decides which stages train (see ``METHODS``)."""

    method: str = "d2t2"
    seed: int = 0
    gamma: float = 0.85  # eq. 4's discount for the steering-guidance targets
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    stages: dict[str, StageConfig] = field(default_factory=dict)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    registered_model_name: str | None = None
    description: str = ""
    #: Intra-op threads for training. The stages' models are small: on a 2-core machine one
    #: thread is faster than two (a second thread mostly adds contention); raise it for large
    #: policies on many cores.
    torch_threads: int = 1


SCHEMAS = {
    "env": EnvConfig,
    "data": DataConfig,
    "stage": StageConfig,
    "experiment": ExperimentConfig,
}


# --- locating configs ------------------------------------------------------------------------


def config_root() -> Path:
    """``$D2T2_CONF`` if set, else the ``conf/`` folder shipped beside the package sources."""
    env = os.environ.get("D2T2_CONF")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for candidate in (here.parents[2] / "conf", here.parent / "conf"):
        if candidate.is_dir():
            return candidate
    raise ConfigError("cannot find the conf/ folder; set D2T2_CONF to its path")


def list_configs(kind: str | None = None) -> dict[str, list[str]]:
    kinds = KINDS if kind is None else (kind,)
    for k in kinds:
        if k not in KINDS:
            raise ConfigError(f"unknown config kind {k!r}; kinds are {', '.join(KINDS)}")
    root = config_root()
    return {k: sorted(p.stem for p in (root / k).glob("*.yaml")) for k in kinds}


def config_path(kind: str, name: str) -> Path:
    path = config_root() / kind / f"{name}.yaml"
    if not path.is_file():
        known = ", ".join(list_configs(kind)[kind]) or "none"
        raise ConfigError(f"no {kind} config named {name!r} (known: {known})")
    return path


def find_kind(name: str) -> str:
    """The kind of a config name (experiment first: ``d2t2 configs show tailgate-d2t2``)."""
    for kind in ("experiment", "stage", "data", "env"):
        if (config_root() / kind / f"{name}.yaml").is_file():
            return kind
    raise ConfigError(f"no config named {name!r}; `d2t2 configs list` shows them")


# --- loading and composing -------------------------------------------------------------------


def _read_yaml(path: Path) -> DictConfig:
    try:
        loaded = OmegaConf.load(path)
    except Exception as err:
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(loaded, DictConfig):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return loaded


def _merge(schema_node: Any, raw: Any, where: str) -> DictConfig:
    try:
        return OmegaConf.merge(schema_node, raw)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: {_describe_omegaconf_error(err)}") from None


def _describe_omegaconf_error(err: OmegaConfBaseException) -> str:
    message = str(err).splitlines()[0]
    key = getattr(err, "full_key", None)
    if key and key not in message:
        message = f"{message} (key {key!r})"
    return message


def load_stage(name_or_node: str | DictConfig | dict, where: str) -> DictConfig:
    """A stage config: a file name in ``conf/stage`` or an inline mapping (``config:`` = base)."""
    if isinstance(name_or_node, str):
        path = config_path("stage", name_or_node)
        return _merge(OmegaConf.structured(StageConfig), _read_yaml(path), str(path))
    node = OmegaConf.create(name_or_node) if isinstance(name_or_node, dict) else name_or_node
    node = copy.deepcopy(node)
    base = node.pop("config", None) if "config" in node else None
    merged = load_stage(base, where) if base else OmegaConf.structured(StageConfig)
    return _merge(merged, node, where)


def load_named(kind: str, name: str) -> DictConfig:
    """A validated env / data / stage config by name."""
    if kind == "experiment":
        return load_experiment(name)
    if kind == "stage":
        return load_stage(name, f"stage {name}")
    path = config_path(kind, name)
    cfg = _merge(OmegaConf.structured(SCHEMAS[kind]), _read_yaml(path), str(path))
    check_required(cfg, str(path))
    return cfg


def _experiment_raw(name: str, seen: tuple[str, ...] = ()) -> tuple[DictConfig, str]:
    """The experiment's own YAML merged over its ``extends`` chain (no schema yet)."""
    if name in seen:
        raise ConfigError(f"experiment {name!r} extends itself through {' -> '.join(seen)}")
    path = config_path("experiment", name)
    raw = _read_yaml(path)
    parent = raw.pop("extends", None)
    if parent is None:
        return raw, str(path)
    base, _ = _experiment_raw(str(parent), (*seen, name))
    return OmegaConf.merge(base, raw), str(path)


def load_experiment(name: str, overrides: list[str] | dict[str, Any] | None = None) -> DictConfig:
    """Compose an experiment: its ``extends`` chain, the named env/data/stage configs it
    refers to, then ``key=value`` overrides; validate; return a resolved DictConfig."""
    raw, where = _experiment_raw(name)
    raw = copy.deepcopy(raw)
    for kind in ("env", "data"):
        ref = raw.get(kind)
        if isinstance(ref, str):
            raw[kind] = load_named(kind, ref)
        elif isinstance(ref, DictConfig) and "config" in ref:
            base = load_named(kind, str(ref.pop("config")))
            raw[kind] = _merge(base, ref, where)
    stages = raw.pop("stages", None) or {}
    resolved_stages = {}
    for stage_name, stage_node in stages.items():
        if stage_name not in STAGE_KINDS:
            raise ConfigError(
                f"{where}: unknown stage {stage_name!r} under 'stages' (stages are "
                f"{', '.join(STAGE_KINDS)})"
            )
        resolved_stages[stage_name] = load_stage(stage_node, f"{where}: stages.{stage_name}")
    cfg = _merge(OmegaConf.structured(ExperimentConfig), raw, where)
    for stage_name, stage_cfg in resolved_stages.items():
        cfg.stages[stage_name] = stage_cfg
    if overrides:
        cfg = apply_overrides(cfg, overrides, where)
    try:
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: {_describe_omegaconf_error(err)}") from None
    validate_experiment(cfg, where)
    return cfg


_OVERRIDE = re.compile(r"^[A-Za-z_][\w.\-]*$")


def apply_overrides(
    cfg: DictConfig, overrides: list[str] | dict[str, Any], where: str
) -> DictConfig:
    """``["stages.policy.params.n_layers=4", "seed=3"]`` (or a dict) onto ``cfg``, type-checked."""
    pairs = (
        list(overrides.items())
        if isinstance(overrides, dict)
        else [_split_override(item) for item in overrides]
    )
    cfg = copy.deepcopy(cfg)
    for key, value in pairs:
        if not _OVERRIDE.match(key):
            raise ConfigError(f"override key {key!r} is not a dotted config key")
        parent_key, _, leaf = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        if parent is None or (
            isinstance(parent, DictConfig)
            and leaf not in parent
            and not _is_open_mapping(cfg, parent_key)
        ):
            raise ConfigError(f"{where}: override {key!r}: no such key (check the spelling)")
        try:
            OmegaConf.update(cfg, key, _parse_value(value), merge=True, force_add=False)
        except OmegaConfBaseException as err:
            raise ConfigError(
                f"{where}: override {key}={value}: {_describe_omegaconf_error(err)}"
            ) from None
    return cfg


def _is_open_mapping(cfg: DictConfig, key: str) -> bool:
    """Free-form dicts (stage params, env kwargs, recipe params) accept new keys; the stage
    registry then checks stage params against the stage's constructor."""
    return key.endswith((".params", ".kwargs", "recipe_params")) or key == "stages"


def _split_override(item: str) -> tuple[str, str]:
    key, sep, value = item.partition("=")
    if not sep or not key:
        raise ConfigError(f"override {item!r} is not key=value (example: seed=3)")
    return key.strip(), value.strip()


def _parse_value(value: Any) -> Any:
    """Strings from the command line become YAML scalars (``4`` -> int, ``[1,2]`` -> list)."""
    if not isinstance(value, str):
        return value
    try:
        return OmegaConf.create({"v": value} if value == "" else f"v: {value}")["v"]
    except Exception:
        return value


# --- validation against the registries -------------------------------------------------------


def check_required(cfg: DictConfig, where: str) -> None:
    """A required value (``???`` in the schema) that no file or override set."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"{where}: missing required value for key {missing[0]!r}")


def validate_experiment(cfg: DictConfig, where: str) -> None:
    check_required(cfg, where)
    if cfg.method not in METHODS:
        raise ConfigError(
            f"{where}: method {cfg.method!r} is unknown (methods: {', '.join(METHODS)})"
        )
    if cfg.data.source is None and cfg.data.recipe is None:
        raise ConfigError(f"{where}: data needs a 'source' (dataset id or .npz) or a 'recipe'")
    for stage_name in METHODS[cfg.method]:
        if stage_name not in cfg.stages:
            raise ConfigError(
                f"{where}: method {cfg.method!r} trains a {stage_name!r} stage but "
                f"'stages.{stage_name}' is not configured"
            )
    for stage_name, stage_cfg in cfg.stages.items():
        validate_stage_params(stage_cfg.kind, stage_cfg.params, f"{where}: stages.{stage_name}")


def validate_stage_params(kind: str, params: Any, where: str) -> None:
    """Check stage params against the registered stage class's constructor signature."""
    from d2t2.stages import STAGES

    if kind not in STAGES:
        raise ConfigError(f"{where}: stage kind {kind!r} is unknown (kinds: {', '.join(STAGES)})")
    signature = inspect.signature(STAGES[kind].__init__)
    accepted = {
        name: p
        for name, p in signature.parameters.items()
        if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    plain = OmegaConf.to_container(params) if isinstance(params, DictConfig) else dict(params)
    for key, value in plain.items():
        if key not in accepted:
            raise ConfigError(
                f"{where}: unknown key 'params.{key}' for a {kind} stage "
                f"(valid: {', '.join(sorted(accepted))})"
            )
        default = accepted[key].default
        if default is not inspect.Parameter.empty and default is not None and value is not None:
            expected = type(default)
            ok = isinstance(value, expected) or (expected is float and isinstance(value, int))
            if isinstance(value, bool) and expected is not bool:
                ok = False
            if not ok:
                raise ConfigError(
                    f"{where}: 'params.{key}' should be {expected.__name__}, got {value!r}"
                )


# --- helpers the pipeline uses ---------------------------------------------------------------


def to_plain(cfg: DictConfig) -> dict[str, Any]:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


def config_hash(*parts: Any) -> str:
    """A short stable digest of JSON-able parts: the cache key of a stage's output."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def schema_fields(kind: str) -> list[str]:
    return [f.name for f in dataclasses.fields(SCHEMAS[kind])]
