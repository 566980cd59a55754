"""The DT family's actor: a policy conditioned on one token kind (:mod:`d2t2.conditioning`),
stepped on a window batch or on KV caches (:mod:`d2t2.actors.modes`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from d2t2.actors.base import Actor, PreviousObservations, StepHistory
from d2t2.actors.histories import History, policy_inputs
from d2t2.actors.modes import EvaluationMode, resolve_mode
from d2t2.conditioning import Token, window_tensors
from d2t2.methods import get_method, get_token


class TransformerActor(Actor):
    """A DT-family policy conditioned on ``token``, stepped in ``mode`` (module docstring): on
    one :class:`StepHistory` shared with the guidance model (``"window"``) or on KV caches of
    their own (``"cache"``)."""

    def __init__(
        self,
        policy,
        token: Token,
        num_envs: int,
        *,
        rtg_target: float | None = None,
        mode: EvaluationMode = "auto",
    ) -> None:
        self.policy = policy
        self.token = token
        self.kind = token.kind
        self.guidance_model = token.guidance
        self.mode = resolve_mode(mode, policy, self.guidance_model)
        self.rtg_target = rtg_target
        self.rtg = torch.full((num_envs,), float(rtg_target or 0.0))
        self.cache = self.guidance_cache = self.history = None
        if self.mode == "cache":
            self.cache = policy.new_cache()
            self.previous = PreviousObservations()
            if self.guidance_model is not None:
                self.guidance_cache = self.guidance_model.new_cache()
        else:
            hp = policy.hparams
            self.history = StepHistory(
                num_envs,
                max(int(hp.context_length), token.context_length),
                hp.obs_dim,
                hp.discrete_actions,
                hp.action_dim,
                column=policy.column,
            )

    @classmethod
    def from_bundle(
        cls,
        bundle,
        num_envs: int,
        *,
        rtg_target: float | None = None,
        mode: EvaluationMode = "auto",
        **_,
    ) -> TransformerActor:
        kind = get_method(bundle.method).token
        if kind == "rtg" and rtg_target is None:
            raise ValueError("a return-conditioned policy needs rtg_target")
        token = Token(kind, bundle.modules)
        target = rtg_target if kind == "rtg" else None
        return cls(bundle.modules["policy"], token, num_envs, rtg_target=target, mode=mode)

    @classmethod
    def mode_of(cls, bundle, mode: EvaluationMode = "auto") -> str:
        guided = get_token(get_method(bundle.method).token).reads_guidance
        return resolve_mode(
            mode, bundle.modules["policy"], bundle.modules["guidance"] if guided else None
        )

    @classmethod
    @torch.no_grad()
    def history_actions(cls, bundle, histories: Sequence[History]) -> np.ndarray:
        """The policy's window over the last steps of each history, recomputed (DT's exact
        evaluation semantics), every step's token computed as at evaluation time."""
        batch = policy_inputs(bundle, histories)
        return bundle.modules["policy"].predict_action(window_tensors(batch)).numpy()

    def begin(self, rows: np.ndarray) -> None:
        mask = torch.from_numpy(np.asarray(rows, dtype=bool))
        if self.history is not None:
            self.history.begin(mask)
        else:
            self.cache.reset_rows(mask)
            self.previous.begin(mask)
            if self.guidance_cache is not None:
                self.guidance_cache.reset_rows(mask)
        if self.rtg_target is not None:
            self.rtg[mask] = float(self.rtg_target)

    def _cached_token(self, obs: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor | None:
        """The token in cache mode: g_zeta steps its own KV cache; the other kinds read the
        current step (in a two-step window after s_{t-1}, for a critic that reads it)."""
        if self.token.spec.reads_guidance:
            self.guidance = self.guidance_model.observe(self.guidance_cache, obs, timesteps)
            return self.token.from_guidance(self.guidance)
        step = {
            "observations": torch.stack([self.previous(obs), obs], 1),
            "timesteps": timesteps[:, None].repeat(1, 2),
            "returns_to_go": self.rtg[:, None].repeat(1, 2),
            "mask": torch.ones(len(obs), 2, dtype=torch.bool),
        }
        return self.token(step)

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        if self.history is None:
            cond = self._cached_token(observations, timesteps)
            return self.policy.observe(self.cache, observations, timesteps, cond)
        self.history.push(observations, timesteps)
        if self.kind == "rtg":
            self.history.set("returns_to_go", self.rtg)
        if self.token.spec.reads_guidance:
            window = self.history.window(self.token.context_length)
            self.guidance = self.guidance_model.predict_guidance(window)
            cond = self.token.from_guidance(self.guidance)
        else:
            cond = self.token(self.history.window(self.token.context_length))
        if cond is not None:
            self.history.set(self.history.column, cond)
        return self.policy.predict_action(
            self.history.window(int(self.policy.hparams.context_length))
        )

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        if self.history is None:
            self.policy.append_action(self.cache, actions, timesteps)
        else:
            self.history.set("actions", actions)
        if self.kind == "rtg":
            # DT: the target shrinks by every reward collected (Chen et al., 2021, Algorithm 1).
            self.rtg -= torch.as_tensor(rewards, dtype=torch.float32)


__all__ = ["TransformerActor"]
