"""Policy bundles: everything deployment needs, as safetensors plus one JSON manifest.

A bundle is a folder::

    manifest.json           format marker, method, env id and kwargs, spaces, config, dataset digest
    policy.safetensors      the trained stage modules, one file each (no pickle anywhere)
    guidance.safetensors    (D2T2, D2T2-n)
    latent.safetensors      (D2T2)
    value.safetensors       (VDT, IQL)

Each module entry of the manifest names a stage *kind* from the stage registry
(:data:`d2t2.stages.STAGES`) and its constructor hyperparameters; loading rebuilds the module
from that registry and fills it with ``safetensors.torch.load_file``, so loading a bundle never
imports an arbitrary path nor unpickles anything. Normalisation statistics are buffers inside the
modules' state dicts.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from d2t2.config.load import validate_stage_params
from d2t2.config.schema import ActorConfig
from d2t2.errors import ConfigError, ModelError
from d2t2.home import NAME_PATTERN, atomic_dir
from d2t2.methods import METHODS

BUNDLE_FORMAT = "d2t2-policy-bundle"
BUNDLE_VERSION = 1
MANIFEST = "manifest.json"
#: Extensions that mean pickle: a bundle holding one is refused before anything is read.
PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".ckpt", ".bin", ".joblib")
#: The steering actor's settings were guidance-stage parameters before the experiment's
#: ``actor:`` section: a bundle of then has them in its guidance module's hparams, and its actor
#: took these where one was absent (the greedy action only, no margin, min_prob 0.05).
LEGACY_ACTOR_PARAMS = ("select", "min_prob", "action_min_prob", "q_margin")
LEGACY_ACTOR_DEFAULTS = {
    "min_prob": 0.05,
    "action_min_prob": 1.0,
    "q_margin": 0.0,
    "twin_margin": 0.0,
}
#: what a recorded ``actor`` section without these keys acted with (the defaults before issue 30)
ACTOR_DEFAULTS_BEFORE_TWIN_MARGIN = {"action_min_prob": 0.1, "twin_margin": 0.0}


@dataclass
class Bundle:
    """A loaded bundle: the manifest and the rebuilt modules (in eval mode)."""

    path: Path
    manifest: dict[str, Any]
    modules: dict[str, Any] = field(default_factory=dict)
    #: the actor settings an older bundle kept among its guidance module's hparams
    legacy_actor: dict[str, Any] = field(default_factory=dict)

    @property
    def method(self) -> str:
        return self.manifest["method"]

    @property
    def actor(self) -> ActorConfig:
        """How the bundle's steering actor acts: the manifest's ``actor`` (since the
        experiment's ``actor:`` section), else what an older bundle's guidance module held."""
        recorded = self.manifest.get("actor")
        if recorded is None:
            recorded = {**LEGACY_ACTOR_DEFAULTS, **self.legacy_actor} if self.legacy_actor else {}
        elif isinstance(recorded, dict):
            recorded = {**ACTOR_DEFAULTS_BEFORE_TWIN_MARGIN, **recorded}
        try:
            return ActorConfig().with_overrides(recorded, f"{self.path / MANIFEST}: actor")
        except ConfigError as err:
            raise ModelError(str(err)) from None

    @property
    def env(self) -> dict[str, Any]:
        return self.manifest["env"]


@dataclass(frozen=True)
class Spaces:
    """What the predict input looks like for one bundle (also the MLflow signature's source)."""

    obs_dim: int
    action_dim: int
    discrete_actions: bool


def bundle_spaces(manifest: Mapping[str, Any]) -> Spaces:
    modules = manifest["modules"]
    hp = modules["policy" if "policy" in modules else "value"]["hparams"]
    return Spaces(int(hp["obs_dim"]), int(hp["action_dim"]), bool(hp["discrete_actions"]))


def save_bundle(path: str | os.PathLike[str], modules: dict[str, Any], manifest: dict) -> Path:
    """Write ``modules`` (name -> stage module with ``hparams``) and the manifest into ``path``.

    Writes into a temporary sibling folder that replaces ``path`` at the end
    (:func:`d2t2.home.atomic_dir`), so a failure never leaves a half-written bundle where a good
    one was.
    """
    # safetensors.torch and the stage registry import torch: reading a manifest does not.
    from safetensors.torch import save_file

    from d2t2.stages import STAGES

    target = Path(path)
    with atomic_dir(target) as tmp:
        entries = {}
        for name, module in modules.items():
            state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
            save_file(state, tmp / f"{name}.safetensors")
            entries[name] = {
                "kind": next(k for k, cls in STAGES.items() if type(module) is cls),
                "hparams": _jsonable(dict(module.hparams)),
                "weights": f"{name}.safetensors",
            }
        full = {"format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, **manifest, "modules": entries}
        (tmp / MANIFEST).write_text(json.dumps(_jsonable(full), indent=2, sort_keys=True) + "\n")
    return target


def manifest_problem(manifest: dict[str, Any]) -> str | None:
    """What is wrong with a manifest's fields (None: nothing), so a tampered or foreign one is
    one line instead of a traceback wherever it is read."""
    experiment = manifest.get("experiment")
    if experiment is not None and (
        not isinstance(experiment, str) or not NAME_PATTERN.match(experiment)
    ):
        # it names the folder `d2t2 evaluate` writes results to: never a path
        return f"experiment {experiment!r} is not a valid name"
    if manifest.get("method") not in METHODS:
        return f"method {manifest.get('method')!r} is not one of {', '.join(METHODS)}"
    env = manifest.get("env")
    if not (
        isinstance(env, dict)
        and isinstance(env.get("id"), str)
        and isinstance(env.get("kwargs", {}), dict)
        and (env.get("max_episode_steps") is None or _positive_int(env["max_episode_steps"]))
    ):
        return "env must be {id: str, kwargs: {...}, max_episode_steps: int | null}"
    if manifest.get("context_length") is not None and not _positive_int(manifest["context_length"]):
        return f"context_length must be a positive integer, got {manifest.get('context_length')!r}"
    layout = manifest.get("obs_layout", {})
    if not isinstance(layout, dict) or not all(
        isinstance(v, list) and len(v) == 2 and all(isinstance(i, int) for i in v) and v[0] <= v[1]
        for v in layout.values()
    ):
        return "obs_layout must map keys to [start, stop] integer columns"
    dataset = manifest.get("dataset", {})
    if not isinstance(dataset, dict) or not all(
        v is None or (isinstance(v, int | float) and not isinstance(v, bool))
        for k, v in dataset.items()
        if k in ("ref_min_score", "ref_max_score", "return_max", "return_mean")
    ):
        return "dataset must be a mapping with numeric scores and returns"
    if not isinstance(manifest.get("actor", {}), dict):
        return "actor must be a mapping of the steering actor's settings"
    modules = manifest.get("modules")
    if not isinstance(modules, dict) or not modules:
        return "the manifest lists no modules"
    for name, entry in modules.items():
        if not (
            isinstance(entry, dict)
            and isinstance(entry.get("kind"), str)
            and isinstance(entry.get("hparams", {}), dict)
            and isinstance(entry.get("weights"), str)
        ):
            return f"module {name!r} must be {{kind: str, hparams: {{...}}, weights: str}}"
    return None


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a bundle folder, checked to be ours; refuses pickled files."""
    folder = Path(path)
    if not folder.is_dir():
        raise ModelError(f"{folder}: no such model bundle folder")
    pickled = sorted(p.name for p in folder.rglob("*") if p.suffix.lower() in PICKLE_SUFFIXES)
    if pickled:
        raise ModelError(
            f"{folder}: refusing a bundle with pickle files ({', '.join(pickled)}); d2t2 bundles "
            "hold only safetensors and a JSON manifest"
        )
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise ModelError(f"{folder}: not a d2t2 model bundle (no {MANIFEST})")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ModelError(f"{manifest_path}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        raise ModelError(f"{manifest_path}: not a d2t2 policy bundle manifest")
    if manifest.get("version") != BUNDLE_VERSION:
        raise ModelError(
            f"{manifest_path}: bundle version {manifest.get('version')} is not supported "
            f"(this d2t2 reads version {BUNDLE_VERSION})"
        )
    problem = manifest_problem(manifest)
    if problem:
        raise ModelError(f"{manifest_path}: {problem}")
    for name, entry in manifest["modules"].items():
        weights = entry.get("weights", "")
        if not weights.endswith(".safetensors") or "/" in weights or "\\" in weights:
            raise ModelError(f"{manifest_path}: module {name!r} must name a local .safetensors")
        if not (folder / weights).is_file():
            raise ModelError(f"{folder}: module {name!r} weights file {weights} is missing")
    return manifest


def load_bundle(path: str | os.PathLike[str], map_location: str = "cpu") -> Bundle:
    """Rebuild every module of a bundle from the stage registry and its safetensors."""
    # safetensors.torch and the stage registry import torch: reading a manifest does not.
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from d2t2.stages import STAGES

    folder = Path(path)
    manifest = read_manifest(folder)
    modules, legacy_actor = {}, {}
    for name, entry in manifest["modules"].items():
        kind, hparams = entry.get("kind"), dict(entry.get("hparams", {}))
        if kind == "guidance":
            legacy_actor.update({k: hparams.pop(k) for k in LEGACY_ACTOR_PARAMS if k in hparams})
        try:
            validate_stage_params(
                kind, hparams, f"{folder / MANIFEST}: modules.{name}", derived_allowed=True
            )
        except ConfigError as err:
            raise ModelError(str(err)) from None
        weights = folder / entry["weights"]
        # the manifest's sizes are checked against the file's before anything is allocated
        _check_shapes(weights, _shapes_of(STAGES[kind], hparams, f"{folder / MANIFEST}: {name}"))
        module = STAGES[kind](**hparams)
        try:
            state = load_file(weights, device=map_location)
        except (SafetensorError, OSError, ValueError) as err:
            raise ModelError(f"{weights}: not a readable safetensors file ({err})") from None
        bad = [k for k, t in state.items() if t.is_floating_point() and not t.isfinite().all()]
        if bad:
            raise ModelError(f"{weights}: non-finite weights (NaN or inf) in {bad[:3]}")
        module.load_state_dict(state)
        module.eval()
        modules[name] = module
    return Bundle(path=folder, manifest=manifest, modules=modules, legacy_actor=legacy_actor)


def _shapes_of(stage_cls, hparams: dict[str, Any], where: str) -> dict[str, tuple[int, ...]]:
    """The state-dict shapes a stage built from ``hparams`` has, built on torch's meta device
    (no memory): a manifest's sizes cost nothing until they are known to fit its weights."""
    import torch

    try:
        with torch.device("meta"):
            module = stage_cls(**hparams)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ModelError(f"{where}: cannot build a {stage_cls.__name__} ({err})") from None
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def _check_shapes(weights: Path, expected: dict[str, tuple[int, ...]]) -> None:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(weights), framework="pt") as f:
            found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as err:
        raise ModelError(f"{weights}: not a readable safetensors file ({err})") from None
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing or unexpected:
        raise ModelError(
            f"{weights}: weights do not match the manifest's stage "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    wrong = [f"{k} {found[k]} != {expected[k]}" for k in expected if found[k] != expected[k]]
    if wrong:
        raise ModelError(f"{weights}: weights do not match the manifest's sizes ({wrong[0]})")


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays and tuples become numbers and lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
