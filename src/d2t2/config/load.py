"""Finding, composing and validating the named configs under ``conf/``.

Kinds (one folder each): ``env`` (the evaluation environment), ``data`` (a dataset and how windows
of it are sampled), ``stage`` (one training stage's hyperparameters and budget) and
``experiment`` (a whole pipeline: a method over an env, a dataset and stages). An experiment
names the others by file name and may ``extends:`` another experiment (the per-task bases
``frozenlake``, ``tailgate``, ...), so the ``TASK-METHOD`` experiments differ from their task
base in one or two lines.

Composition and ``key=value`` overrides go through OmegaConf structured configs over the
dataclasses of :mod:`d2t2.config.schema`, so an unknown key, a wrong type or a missing value is
caught and reported as one :class:`~d2t2.errors.ConfigError` naming the key and the file; then
every schema's ``problems()`` and the stage registry check values and ranges. Names map to
classes through explicit registries (:mod:`d2t2.methods`, :data:`d2t2.stages.STAGES`): a config
can never name an import path. Interpolations may only reference other keys
(``${data.recipe_params.p}``): resolvers such as ``${oc.env:...}`` are refused, so nothing from
the environment ends up in a logged config.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import inspect
import os
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from d2t2.config.schema import SCHEMAS, ExperimentConfig, StageConfig
from d2t2.errors import ConfigError
from d2t2.home import safe_name
from d2t2.methods import METHODS, STAGE_NAMES, Method

KINDS = ("env", "data", "stage", "experiment")
#: Keys renamed or removed, with the hint a user gets when a file or override still uses them.
RENAMED = {
    "gamma": "'gamma' was renamed 'steering_gamma' (eq. 4's discount of the steering targets; "
    "IQL's TD discount is stages.value.params.gamma)",
}
_RESOLVER = re.compile(r"\$\{\s*[\w.\-]+\s*:")
_KEY = re.compile(r"^[A-Za-z_][\w.\-]*$")


# --- locating configs ------------------------------------------------------------------------


def config_root() -> Path:
    """``$D2T2_CONF`` if set, else the ``conf/`` folder shipped beside the package sources."""
    env = os.environ.get("D2T2_CONF")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for candidate in (here.parents[3] / "conf", here.parents[1] / "conf"):
        if candidate.is_dir():
            return candidate
    raise ConfigError("cannot find the conf/ folder; set D2T2_CONF to its path")


def _files(kind: str) -> list[str]:
    return sorted(p.stem for p in (config_root() / kind).glob("*.yaml"))


def _run_methods() -> list[Method]:
    """The methods that have ``TASK-METHOD`` experiments, longest name first (so that
    ``hopper-medium-d2t2-n`` splits at ``d2t2-n``, not at ``d2t2``)."""
    return sorted((m for m in METHODS.values() if not m.diagnostic), key=lambda m: -len(m.name))


def _split_task_method(name: str, files: set[str]) -> tuple[str, Method] | None:
    for method in _run_methods():
        task = name.removesuffix(f"-{method.name}")
        if task != name and task in files and not task.startswith("_"):
            return task, method
    return None


def task_bases() -> list[str]:
    """Experiment files that are tasks: not ``TASK-METHOD`` of another file, and not an
    abstract base (a name starting with ``_``, e.g. ``_d4rl-mujoco``: settings shared by a
    family of tasks)."""
    files = set(_files("experiment"))
    return sorted(f for f in files if not f.startswith("_") and not _split_task_method(f, files))


def derived_experiment(name: str) -> str | None:
    """The YAML of experiment ``name`` when it is ``TASK-METHOD`` with no file of its own: the
    task's base with ``method: METHOD`` and what the method's record needs
    (:attr:`d2t2.methods.Method.stage_params`); None otherwise."""
    files = set(_files("experiment"))
    if name in files:
        return None
    split = _split_task_method(name, files)
    if split is None:
        return None
    task, method = split
    needs = {"stages": {name: {"params": dict(p)} for name, p in method.stage_params.items()}}
    body = OmegaConf.to_yaml(OmegaConf.create(needs)) if method.stage_params else ""
    return f"extends: {task}\nmethod: {method.name}\n{body}"


def list_configs(kind: str | None = None) -> dict[str, list[str]]:
    """Config names by kind; experiments include every task's derived ``TASK-METHOD`` and leave
    out the abstract bases (``_NAME``: shared settings, not runnable; ``configs show`` them)."""
    kinds = KINDS if kind is None else (kind,)
    for k in kinds:
        if k not in KINDS:
            raise ConfigError(f"unknown config kind {k!r}; kinds are {', '.join(KINDS)}")
    out = {k: _files(k) for k in kinds}
    if "experiment" in out:
        derived = {f"{t}-{m.name}" for t in task_bases() for m in _run_methods()}
        runnable = {name for name in out["experiment"] if not name.startswith("_")}
        out["experiment"] = sorted(runnable | derived)
    return out


def config_path(kind: str, name: str) -> Path:
    """The file of config ``name``: a plain name, looked up in ``conf/KIND`` only (a path or
    ``..`` is refused, so a config name can never read a file elsewhere). A derived
    ``TASK-METHOD`` experiment has none: see :func:`config_text`."""
    safe_name(name, f"{kind} config name")
    path = config_root() / kind / f"{name}.yaml"
    if not path.is_file():
        names = list_configs(kind)[kind]
        close = difflib.get_close_matches(name, names, n=3)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        if len(names) <= 12:
            hint += f"known: {', '.join(names) or 'none'}"
        else:
            hint += f"`d2t2 configs list {kind}` lists all {len(names)}"
        raise ConfigError(f"no {kind} config named {name!r} ({hint})")
    return path


def config_text(kind: str, name: str) -> str:
    """The config's YAML as written: its file, or a derived experiment's composition."""
    if kind == "experiment":
        safe_name(name, "experiment config name")
        derived = derived_experiment(name)
        if derived is not None:
            return derived
    return config_path(kind, name).read_text()


def find_kind(name: str) -> str:
    """The kind of a config name (experiment first: ``d2t2 configs show tailgate-d2t2``)."""
    safe_name(name, "config name")
    if derived_experiment(name) is not None:
        return "experiment"
    for kind in ("experiment", "stage", "data", "env"):
        if (config_root() / kind / f"{name}.yaml").is_file():
            return kind
    raise ConfigError(f"no config named {name!r}; `d2t2 configs list` shows them")


# --- overrides -------------------------------------------------------------------------------


def parse_overrides(pairs: Sequence[str], what: str = "override") -> dict[str, Any]:
    """``["seed=3", "stages.policy.params.n_layer=4"]`` -> ``{"seed": 3, ...}``: the one
    ``key=value`` parser of the command line (config overrides, recipe parameters, env kwargs).
    Values are YAML scalars or flow collections (``4`` -> int, ``0.5`` -> float, ``[1,2]`` ->
    list, ``true`` -> bool, anything else a string)."""
    out: dict[str, Any] = {}
    for item in pairs:
        key, sep, value = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"{what} {item!r} is not key=value (example: seed=3)")
        out[key] = parse_value(value.strip())
    return out


def parse_value(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    if _RESOLVER.search(value):
        raise ConfigError(f"value {value!r}: resolvers (${{name:...}}) are not allowed")
    try:
        parsed = OmegaConf.create({"v": value} if value == "" else f"v: {value}")["v"]
    except Exception:
        return value
    if isinstance(parsed, DictConfig | ListConfig):
        return OmegaConf.to_container(parsed)
    return parsed


def _apply_overrides(cfg: DictConfig, pairs: Mapping[str, Any], where: str) -> DictConfig:
    cfg = copy.deepcopy(cfg)
    for key, value in pairs.items():
        if not _KEY.match(key):
            raise ConfigError(f"override key {key!r} is not a dotted config key")
        _refuse_renamed(key.split(".")[0], f"{where}: override {key!r}")
        parent_key, _, leaf = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        if parent is None or (
            isinstance(parent, DictConfig) and leaf not in parent and not _open(parent_key)
        ):
            raise ConfigError(f"{where}: override {key!r}: no such key (check the spelling)")
        try:
            OmegaConf.update(cfg, key, parse_value(value), merge=True, force_add=False)
        except OmegaConfBaseException as err:
            raise ConfigError(f"{where}: override {key}={value}: {_describe(err)}") from None
    return cfg


def _open(key: str) -> bool:
    """Free-form mappings (stage params, env kwargs, recipe params) accept new keys; the stage
    registry then checks stage params against the stage's constructor."""
    return key.endswith((".params", ".kwargs", "recipe_params")) or key == "stages"


def _refuse_renamed(key: str, where: str) -> None:
    if key in RENAMED:
        raise ConfigError(f"{where}: {RENAMED[key]}")


# --- reading and composing -------------------------------------------------------------------


def read_yaml(path: Path) -> DictConfig:
    try:
        text = path.read_text()
        loaded = OmegaConf.create(text) if text.strip() else OmegaConf.create({})
    except Exception as err:
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(loaded, DictConfig):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    if _RESOLVER.search(text):
        raise ConfigError(
            f"{path}: resolvers (${{name:...}}, e.g. ${{oc.env:...}}) are not allowed in configs; "
            "reference other keys only (${data.recipe_params.p})"
        )
    return loaded


def describe_error(err: OmegaConfBaseException) -> str:
    return _describe(err)


def _merge(schema_node: Any, raw: Any, where: str) -> DictConfig:
    try:
        return OmegaConf.merge(schema_node, raw)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: {_describe(err)}") from None


def _describe(err: OmegaConfBaseException) -> str:
    """OmegaConf's error as one line naming the key."""
    message = str(err).splitlines()[0]
    key = getattr(err, "full_key", None)
    if isinstance(err, ConfigKeyError) and message.startswith("Key '") and key:
        return f"unknown key {key!r} (check the spelling; `d2t2 configs show` lists the keys)"
    if key and key not in message:
        message = f"{message} (key {key!r})"
    return message


def _stage_node(name_or_node: str | DictConfig | dict, where: str) -> DictConfig:
    """A stage config: a file name in ``conf/stage`` or an inline mapping (``config:`` = base)."""
    if isinstance(name_or_node, str):
        path = config_path("stage", name_or_node)
        return _merge(OmegaConf.structured(StageConfig), read_yaml(path), str(path))
    node = OmegaConf.create(name_or_node) if isinstance(name_or_node, dict) else name_or_node
    node = copy.deepcopy(node)
    base = node.pop("config", None) if "config" in node else None
    merged = _stage_node(str(base), where) if base else OmegaConf.structured(StageConfig)
    return _merge(merged, node, where)


def _named_node(kind: str, name: str) -> DictConfig:
    if kind == "stage":
        return _stage_node(name, f"stage {name}")
    path = config_path(kind, name)
    return _merge(OmegaConf.structured(SCHEMAS[kind]), read_yaml(path), str(path))


#: Dotted ``key: value`` pairs computed from the composed experiment (before the overrides), e.g.
#: ``--smoke``'s budgets for each configured stage (d2t2.pipeline.run.smoke_overrides).
Profile = Callable[[Any], Mapping[str, Any]]


def _experiment_raw(name: str, seen: tuple[str, ...] = ()) -> tuple[DictConfig, str]:
    """The experiment's own YAML merged over its ``extends`` chain (no schema yet)."""
    if name in seen:
        raise ConfigError(f"experiment {name!r} extends itself through {' -> '.join(seen)}")
    derived = derived_experiment(name)  # no file is read for it; config_path checks the name
    if derived is not None:
        raw = OmegaConf.create(derived)
        path: Path | str = f"experiment {name} (derived: {raw.extends} with method={raw.method})"
    else:
        path = config_path("experiment", name)
        raw = read_yaml(path)
    for key in raw:
        _refuse_renamed(str(key), str(path))
    parent = raw.pop("extends", None)
    if parent is None:
        return raw, str(path)
    base, _ = _experiment_raw(str(parent), (*seen, name))
    return OmegaConf.merge(base, raw), str(path)


def _experiment_node(
    name: str, overrides: Mapping[str, Any], profile: Profile | None = None
) -> tuple[DictConfig, str]:
    raw, where = _experiment_raw(name)
    raw = copy.deepcopy(raw)
    for kind in ("env", "data"):
        ref = raw.get(kind)
        if isinstance(ref, str):
            raw[kind] = _named_node(kind, ref)
        elif isinstance(ref, DictConfig) and "config" in ref:
            base = _named_node(kind, str(ref.pop("config")))
            raw[kind] = _merge(base, ref, where)
    stages = raw.pop("stages", None) or {}
    resolved_stages = {}
    for stage_name, stage_node in stages.items():
        if stage_name not in STAGE_NAMES:
            raise ConfigError(
                f"{where}: unknown stage {stage_name!r} under 'stages' (stages are "
                f"{', '.join(STAGE_NAMES)})"
            )
        resolved_stages[stage_name] = _stage_node(stage_node, f"{where}: stages.{stage_name}")
    cfg = _merge(OmegaConf.structured(ExperimentConfig), raw, where)
    for stage_name, stage_cfg in resolved_stages.items():
        cfg.stages[stage_name] = stage_cfg
    overrides = dict(overrides)
    size = overrides.pop("size", None)
    cfg = _apply_size(cfg, str(cfg.size if size is None else size), where)
    if profile is not None:
        cfg = _apply_overrides(cfg, profile(cfg), where)
    if overrides:
        cfg = _apply_overrides(cfg, overrides, where)
    try:
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as err:
        raise ConfigError(f"{where}: {_describe(err)}") from None
    return cfg, where


def _apply_size(cfg: DictConfig, size: str, where: str) -> DictConfig:
    """The experiment with its size profile ``size`` applied (``default``: as the file is)."""
    if size == "default":
        cfg.size = size
        return cfg
    profiles = cfg.get("sizes") or {}
    if size not in profiles:
        known = ", ".join(["default", *profiles])
        raise ConfigError(f"{where}: size {size!r} is not defined here (sizes: {known})")
    pairs = OmegaConf.to_container(profiles[size])
    if not isinstance(pairs, dict) or any(k in ("size", "sizes") for k in pairs):
        raise ConfigError(f"{where}: sizes.{size} must map dotted config keys to values")
    cfg = _apply_overrides(cfg, pairs, f"{where}: sizes.{size}")
    cfg.size = size
    return cfg


def _to_object(node: DictConfig, where: str) -> Any:
    missing = sorted(OmegaConf.missing_keys(node))
    if missing:
        raise ConfigError(f"{where}: missing required value for key {missing[0]!r}")
    return OmegaConf.to_object(node)


def _report(problems: Mapping[str, str], where: str) -> None:
    if problems:
        key, message = next(iter(problems.items()))
        raise ConfigError(f"{where}: {key}: {message}")


def load_named(kind: str, name: str) -> Any:
    """A validated config by name: an :class:`ExperimentConfig`, or the env / data / stage
    schema object."""
    if kind == "experiment":
        return load_experiment(name)
    if kind not in KINDS:
        raise ConfigError(f"unknown config kind {kind!r}; kinds are {', '.join(KINDS)}")
    where = str(config_path(kind, name))
    obj = _to_object(_named_node(kind, name), where)
    _report(obj.problems(), where)
    if kind == "stage":
        validate_stage_params(obj.kind, obj.params, where)
    return obj


def load_experiment(
    name: str, overrides: Mapping[str, Any] | None = None, profile: Profile | None = None
) -> ExperimentConfig:
    """Compose an experiment (its ``extends`` chain, the env / data / stage configs it names,
    its size, the pairs ``profile(composed config)`` returns, then ``overrides``), validate
    every value, and return the typed config."""
    node, where = _experiment_node(name, dict(overrides or {}), profile)
    cfg: ExperimentConfig = _to_object(node, where)
    if cfg.method not in METHODS:
        raise ConfigError(
            f"{where}: method {cfg.method!r} is unknown (methods: {', '.join(METHODS)})"
        )
    _report(cfg.problems(), where)
    for stage_name in METHODS[cfg.method].stages:
        if stage_name not in cfg.stages:
            raise ConfigError(
                f"{where}: method {cfg.method!r} trains a {stage_name!r} stage but "
                f"'stages.{stage_name}' is not configured"
            )
    for stage_name, stage_cfg in cfg.stages.items():
        validate_stage_params(stage_cfg.kind, stage_cfg.params, f"{where}: stages.{stage_name}")
    _check_method_needs(cfg, where)
    return cfg


def _check_method_needs(cfg: ExperimentConfig, where: str) -> None:
    """The stage params a method cannot run without (its ``stage_params``) hold, also when
    ``method=`` is set on another experiment."""
    method = METHODS[cfg.method]
    for stage_name, needs in method.stage_params.items():
        for key, value in needs.items():
            got = cfg.stages[stage_name].params.get(key)
            if got != value:
                raise ConfigError(
                    f"{where}: method {cfg.method!r} needs stages.{stage_name}.params.{key}="
                    f"{value} (got {got!r}); run TASK-{cfg.method} or set it"
                )
    if "value" not in method.stages:
        for stage_name in method.stages:
            if cfg.stages[stage_name].params.get("weighting") == "advantage":
                raise ConfigError(
                    f"{where}: stages.{stage_name}.params.weighting=advantage reads the value "
                    f"stage's Q and V, which method {cfg.method!r} does not train; drop it or "
                    "use a method with a value stage (e.g. d2t2-steer-n)"
                )


# --- stage params against the stage registry -------------------------------------------------


def validate_stage_params(
    kind: str, params: Mapping[str, Any], where: str, *, derived_allowed: bool = False
) -> None:
    """Check stage params against the registered stage class: names (its constructor), types
    (its defaults), ranges (:meth:`~d2t2.stages.common.StageModule.param_problems`). Params the
    data and the method decide are refused unless ``derived_allowed`` (a bundle's manifest)."""
    from d2t2.stages import STAGES  # torch and lightning: config validation and --help stay light

    if kind not in STAGES:
        raise ConfigError(f"{where}: stage kind {kind!r} is unknown (kinds: {', '.join(STAGES)})")
    stage_cls = STAGES[kind]
    signature = inspect.signature(stage_cls.__init__)
    accepted = {
        name: p
        for name, p in signature.parameters.items()
        if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    plain = dict(params)
    if not derived_allowed:
        clash = sorted(set(plain) & set(stage_cls.derived_params))
        if clash:
            raise ConfigError(
                f"{where}: params.{clash[0]} comes from the data or the method, not the config "
                + ("(set data.context_length)" if clash[0] == "context_length" else "(remove it)")
            )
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
    defaults = {
        k: p.default for k, p in accepted.items() if p.default is not inspect.Parameter.empty
    }
    problems = stage_cls.param_problems({**defaults, **plain})
    _report({f"params.{k}": v for k, v in problems.items()}, where)


# --- helpers the pipeline uses ---------------------------------------------------------------


def to_dict(cfg: Any) -> dict[str, Any]:
    """A schema object as plain JSON-able data (for manifests, logs and cache keys)."""
    return dataclasses.asdict(cfg)


def to_yaml(cfg: Any) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


__all__ = [
    "KINDS",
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
