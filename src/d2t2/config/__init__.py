"""The config registry: named YAML configs under ``conf/`` validated against the dataclass
schemas of :mod:`d2t2.config.schema` by :mod:`d2t2.config.load`."""

from d2t2.config.load import (
    KINDS,
    config_path,
    config_root,
    config_text,
    derived_experiment,
    find_kind,
    list_configs,
    load_experiment,
    load_named,
    parse_overrides,
    parse_value,
    to_dict,
    to_yaml,
    validate_stage_params,
)
from d2t2.config.schema import (
    ActorConfig,
    DataConfig,
    EnvConfig,
    EvaluationConfig,
    ExperimentConfig,
    StageConfig,
    SweepConfig,
    TrainerConfig,
)

__all__ = [
    "KINDS",
    "DataConfig",
    "EnvConfig",
    "ActorConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "StageConfig",
    "SweepConfig",
    "TrainerConfig",
    "config_path",
    "config_text",
    "derived_experiment",
    "config_root",
    "find_kind",
    "list_configs",
    "load_experiment",
    "load_named",
    "parse_overrides",
    "parse_value",
    "to_dict",
    "to_yaml",
    "validate_stage_params",
]
