"""One batched, incremental actor per method (paper Algorithm 2 and its baselines).

The rollout engine (:mod:`d2t2.evaluation.rollout`) drives every actor through three calls per
environment step, for all ``B`` sub-environments at once:

* :meth:`Actor.begin` ``(rows)`` - these rows start a new episode: forget their history
  (KV-cache rows are masked out with :meth:`d2t2.nn.KVCache.reset_rows`, the return-to-go is
  reset to the target);
* :meth:`Actor.act` ``(observations, timesteps)`` - a_t for every row (discrete: int64 (B,);
  continuous: the policy's tanh mean in [-1, 1], (B, A));
* :meth:`Actor.record` ``(actions, timesteps, rewards)`` - the action actually taken goes into
  the policy's cache (the next step's ``(cond, s, a)`` context) and the rewards decrement DT's
  return-to-go.

Conditioning per method (what the policy's conditioning token receives at step t):

=======  =================================================================================
method   conditioning
=======  =================================================================================
bc       none
dt       return-to-go: ``target - sum of rewards so far`` (DT(m): dataset's top return)
vdt      V(s_t) from the bundle's IQL value module
d2t2-n   G_t = g_zeta(s_{t-k..t}) from the guidance module's own KV cache
d2t2     the VAE posterior mean of G_t (latent module ``encode``)
iql      no transformer: the IQL actor's greedy action ``value.act(s_t)``
=======  =================================================================================

Every actor keeps the last G_t it computed in :attr:`Actor.guidance` (D2T2 methods only), which
the FrozenLake plots use to show where the guidance points.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from d2t2.errors import ModelError

TRANSFORMER_METHODS = ("bc", "dt", "vdt", "d2t2-n", "d2t2")


class Actor:
    """Base: a stateless actor (IQL). Subclasses keep per-row episode state."""

    #: The last G_t per row (B, obs_dim), raw observation space; None for non-D2T2 methods.
    guidance: torch.Tensor | None = None

    def begin(self, rows: np.ndarray) -> None:
        """``rows`` (B,) bool: these sub-environments start a new episode."""

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        """The actions taken at ``timesteps`` and the rewards they earned."""


class IQLActor(Actor):
    """The IQL baseline: the value stage's actor network, one state at a time (no context)."""

    def __init__(self, value_module) -> None:
        self.value = value_module

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        return self.value.act(observations)


class TransformerActor(Actor):
    """A DT-family policy stepped on its KV cache, with a method-specific conditioning."""

    def __init__(
        self,
        policy,
        num_envs: int,
        *,
        rtg_target: float | None = None,
        value=None,
        guidance=None,
        latent=None,
    ) -> None:
        self.policy = policy
        self.kind = policy.conditioning
        self.cache = policy.new_cache()
        self.rtg_target = rtg_target
        self.value = value
        self.guidance_model = guidance
        self.guidance_cache = guidance.new_cache() if guidance is not None else None
        self.latent = latent
        self.rtg = torch.full((num_envs,), float(rtg_target or 0.0))

    def begin(self, rows: np.ndarray) -> None:
        mask = torch.from_numpy(np.asarray(rows, dtype=bool))
        self.cache.reset_rows(mask)
        if self.guidance_cache is not None:
            self.guidance_cache.reset_rows(mask)
        if self.rtg_target is not None:
            self.rtg[mask] = float(self.rtg_target)

    def _conditioning(self, obs: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor | None:
        if self.kind == "none":
            return None
        if self.kind == "rtg":
            return self.rtg
        if self.kind == "value":
            return self.value.value(obs)
        # guidance / latent: g_zeta steps on its own cache of states (eq. 5).
        self.guidance = self.guidance_model.observe(self.guidance_cache, obs, timesteps)
        if self.kind == "latent":
            return self.latent.encode(self.guidance)
        return self.guidance

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        cond = self._conditioning(observations, timesteps)
        return self.policy.observe(self.cache, observations, timesteps, cond)

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        self.policy.append_action(self.cache, actions, timesteps)
        if self.kind == "rtg":
            # DT: the target shrinks by every reward collected (Chen et al., 2021, Algorithm 1).
            self.rtg -= torch.as_tensor(rewards, dtype=torch.float32)


def _module(bundle, name: str):
    module = bundle.modules.get(name)
    if module is None:
        raise ModelError(
            f"{bundle.path}: method {bundle.method!r} needs a {name!r} module, which the bundle "
            f"does not hold (it has {', '.join(sorted(bundle.modules)) or 'none'})"
        )
    return module


def make_actor(bundle, num_envs: int, rtg_target: float | None = None) -> Actor:
    """The actor for ``bundle``'s method; ``rtg_target`` is required for DT only."""
    method = bundle.method
    if method == "iql":
        return IQLActor(_module(bundle, "value"))
    if method not in TRANSFORMER_METHODS:
        raise ModelError(f"{bundle.path}: unknown method {method!r} in the manifest")
    policy = _module(bundle, "policy")
    kwargs: dict[str, Any] = {}
    if policy.conditioning == "rtg":
        if rtg_target is None:
            raise ValueError("a return-conditioned policy needs rtg_target")
        kwargs["rtg_target"] = rtg_target
    elif policy.conditioning == "value":
        kwargs["value"] = _module(bundle, "value")
    elif policy.conditioning in ("guidance", "latent"):
        kwargs["guidance"] = _module(bundle, "guidance")
        if policy.conditioning == "latent":
            kwargs["latent"] = _module(bundle, "latent")
    return TransformerActor(policy, num_envs, **kwargs)


def obs_dim_of(bundle) -> int:
    """The flat observation size every module of the bundle was built for."""
    dims = {int(m.hparams.obs_dim) for m in bundle.modules.values()}
    if len(dims) != 1:
        raise ModelError(f"{bundle.path}: modules disagree on obs_dim ({sorted(dims)})")
    return dims.pop()


def action_spec_of(bundle) -> tuple[bool, int]:
    """(discrete, action_dim) of the module that acts (the policy, or IQL's value stage)."""
    module = bundle.modules.get("policy") or _module(bundle, "value")
    return bool(module.hparams.discrete_actions), int(module.hparams.action_dim)


__all__ = ["Actor", "IQLActor", "TransformerActor", "action_spec_of", "make_actor", "obs_dim_of"]
