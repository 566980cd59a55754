"""The actor of a bundle: the one dispatch from a method record's ``actor`` to the class that
runs it, live in the rollout engine (:func:`make_actor`) or on a batch of served histories
(:func:`predict_actions`), and the facts about the bundle's spaces the engines need."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from d2t2.actors.base import Actor, IQLActor
from d2t2.actors.histories import History
from d2t2.actors.modes import EvaluationMode
from d2t2.actors.steering import SteeringActor
from d2t2.actors.transformer import TransformerActor
from d2t2.config.schema import ActorConfig
from d2t2.errors import ModelError
from d2t2.methods import Method, get_method

#: :attr:`d2t2.methods.Method.actor` -> the class that acts for the method
ACTORS: dict[str, type[Actor]] = {
    "iql": IQLActor,
    "transformer": TransformerActor,
    "steering": SteeringActor,
}


def bundle_module(bundle, name: str):
    """``bundle``'s ``name`` module; a clear error where the bundle does not hold it."""
    module = bundle.modules.get(name)
    if module is None:
        raise ModelError(
            f"{bundle.path}: method {bundle.method!r} needs a {name!r} module, which the bundle "
            f"does not hold (it has {', '.join(sorted(bundle.modules)) or 'none'})"
        )
    return module


def bundle_method(bundle) -> Method:
    try:
        return get_method(bundle.method)
    except Exception:
        raise ModelError(
            f"{bundle.path}: unknown method {bundle.method!r} in the manifest"
        ) from None


def actor_class(bundle) -> type[Actor]:
    """The class that acts for ``bundle``'s method, once the bundle holds every module the
    method deploys."""
    method = bundle_method(bundle)
    for name in method.bundle_modules:
        bundle_module(bundle, name)
    return ACTORS[method.actor]


def bundle_mode(bundle, mode: EvaluationMode = "auto") -> str | None:
    """The resolved mode ``bundle``'s actor runs in; None for IQL (no transformer)."""
    return actor_class(bundle).mode_of(bundle, mode)


def make_actor(
    bundle,
    num_envs: int,
    rtg_target: float | None = None,
    mode: EvaluationMode = "auto",
    settings: ActorConfig | None = None,
) -> Actor:
    """The actor of ``bundle``'s method; ``rtg_target`` is required for DT only; ``settings``
    (ours only) default to the bundle's own (:attr:`d2t2.bundle.Bundle.actor`)."""
    return actor_class(bundle).from_bundle(
        bundle, num_envs, rtg_target=rtg_target, mode=mode, settings=settings
    )


def predict_actions(bundle, histories: Sequence[History]) -> np.ndarray:
    """a_t for each history (:mod:`d2t2.actors.histories`): what a served model answers."""
    if not histories:
        raise ModelError("no histories to predict actions for")
    return actor_class(bundle).history_actions(bundle, histories)


def obs_dim_of(bundle) -> int:
    """The flat observation size every module of the bundle was built for."""
    dims = {int(m.hparams.obs_dim) for m in bundle.modules.values()}
    if len(dims) != 1:
        raise ModelError(f"{bundle.path}: modules disagree on obs_dim ({sorted(dims)})")
    return dims.pop()


def action_spec_of(bundle) -> tuple[bool, int]:
    """(discrete, action_dim) of the module that acts (the policy, or IQL's value stage)."""
    module = bundle.modules.get("policy") or bundle_module(bundle, "value")
    return bool(module.hparams.discrete_actions), int(module.hparams.action_dim)


__all__ = [
    "ACTORS",
    "action_spec_of",
    "actor_class",
    "bundle_method",
    "bundle_mode",
    "bundle_module",
    "make_actor",
    "obs_dim_of",
    "predict_actions",
]
