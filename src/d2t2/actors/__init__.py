"""Actors: one batched actor per method (paper Algorithm 2 and its baselines), below both the
evaluation engine and serving, which run the same classes.

The rollout engine (:mod:`d2t2.evaluation.rollout`) drives every actor through three calls per
environment step, for all ``B`` sub-environments at once:

* :meth:`Actor.begin` ``(rows)`` - these rows start a new episode: forget their history
  (window rows are cleared to padding, KV-cache rows masked out with
  :meth:`d2t2.nn.KVCache.reset_rows`, the return-to-go is reset to the target);
* :meth:`Actor.act` ``(observations, timesteps)`` - a_t for every row (discrete: int64 (B,);
  continuous: the policy's tanh mean in [-1, 1], (B, A));
* :meth:`Actor.record` ``(actions, timesteps, rewards)`` - the action actually taken goes into
  the policy's context (the next step's ``(cond, s, a)`` history) and the rewards decrement
  DT's return-to-go.

Modes: the transformers run in one of :mod:`d2t2.actors.modes` (``"window"`` on a
:class:`StepHistory` shared by the guidance model and the policy, ``"cache"`` on KV caches).

The actor of a method and the token its policy receives come from the method's record
(:mod:`d2t2.methods`); the token is computed by :class:`d2t2.conditioning.Token` on the actor's
window of the last steps (``"window"``), or from g_zeta's KV cache (``"cache"``). DT's
``returns_to_go`` column holds ``target - sum of rewards so far`` (DT(m): the dataset's top
return); IQL has no transformer and acts with its actor's greedy action ``value.act(s_t)``.
Ours, ``d2t2-steer(-n)``, runs :class:`SteeringActor`: its token is a choice among g_zeta's
likely codes, made by the critic, rather than a function of the history.

Every actor keeps the last G_t it computed in :attr:`Actor.guidance` (D2T2 methods only), which
the evaluation's guidance plots use to show where the guidance points.

Serving asks the same classes for the action of each of a batch of histories
(:func:`predict_actions`, :mod:`d2t2.actors.histories`).

==================================  ===========================================================
module                              holds
==================================  ===========================================================
:mod:`~d2t2.actors.base`            the :class:`Actor` interface, :class:`StepHistory`, IQL's actor
:mod:`~d2t2.actors.transformer`     the DT family's :class:`TransformerActor`
:mod:`~d2t2.actors.steering`        ours, :class:`SteeringActor`
:mod:`~d2t2.actors.histories`       served histories as a dataset, the policy's window over them
:mod:`~d2t2.actors.build`           the dispatch from a method's ``actor`` to its class
:mod:`~d2t2.actors.modes`           ``window`` / ``cache`` / ``auto``
==================================  ===========================================================

Importing the package is cheap: its names load their module on first use (the command line
reads :mod:`d2t2.actors.modes`, which is torch-free, to build ``--help``).
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the module of this package that defines it
_HOMES = {
    "Actor": "base",
    "IQLActor": "base",
    "PreviousObservations": "base",
    "StepHistory": "base",
    "TransformerActor": "transformer",
    "SteeringActor": "steering",
    "History": "histories",
    "history_store": "histories",
    "policy_inputs": "histories",
    "EVALUATION_MODES": "modes",
    "EvaluationMode": "modes",
    "resolve_mode": "modes",
    "ACTORS": "build",
    "action_spec_of": "build",
    "actor_class": "build",
    "bundle_method": "build",
    "bundle_mode": "build",
    "bundle_module": "build",
    "make_actor": "build",
    "obs_dim_of": "build",
    "predict_actions": "build",
}


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'd2t2.actors' has no attribute {name!r}")
    return getattr(importlib.import_module(f"d2t2.actors.{home}"), name)


__all__ = sorted(_HOMES)
