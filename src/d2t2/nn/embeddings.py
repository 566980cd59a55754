"""Per-step token embeddings for the trajectory transformers.

Each step t becomes up to three tokens, in this order: ``cond_t`` (return-to-go, value,
guidance or latent: whatever the method conditions on), ``s_t``, ``a_t``. Every token of step t
gets the same timestep embedding added: that is the only positional signal (see
:mod:`d2t2.nn.transformer` for why this matters to the KV cache).
"""

from __future__ import annotations

import torch
from torch import nn


class StepEmbedding(nn.Module):
    """Embeds (cond, state, action) per step and interleaves them into one token sequence.

    * timesteps: ``nn.Embedding(max_timestep, C)``; timesteps beyond ``max_timestep - 1`` (an
      evaluation episode longer than any in the data) share the last embedding.
    * states: linear (continuous or one-hot observations).
    * actions: ``nn.Embedding`` for discrete actions, linear for continuous ones.
    * conditioning: linear from ``cond_dim`` (1 for a scalar rtg / value); 0 = no such token.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete_actions: bool,
        cond_dim: int,
        use_actions: bool,
        n_embd: int,
        max_timestep: int,
    ) -> None:
        super().__init__()
        self.max_timestep = max_timestep
        self.discrete_actions = discrete_actions
        self.use_actions = use_actions
        self.timestep = nn.Embedding(max_timestep, n_embd)
        self.state = nn.Linear(obs_dim, n_embd)
        self.cond = nn.Linear(cond_dim, n_embd) if cond_dim > 0 else None
        self.action = None
        if use_actions:
            self.action = (
                nn.Embedding(action_dim, n_embd)
                if discrete_actions
                else nn.Linear(action_dim, n_embd)
            )
        self.kinds = [k for k, m in (("cond", self.cond), ("state", self.state)) if m is not None]
        if use_actions:
            self.kinds.append("action")

    @property
    def tokens_per_step(self) -> int:
        return len(self.kinds)

    @property
    def state_index(self) -> int:
        return self.kinds.index("state")

    def _time(self, timesteps: torch.Tensor) -> torch.Tensor:
        return self.timestep(timesteps.clamp(0, self.max_timestep - 1))

    def _embed(self, kind: str, x: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """One kind of token for (B, K) steps -> (B, K, C)."""
        if kind == "action" and not self.discrete_actions and x.dim() == timesteps.dim():
            x = x.unsqueeze(-1)  # (B, K) continuous 1-D actions -> (B, K, 1)
        module = {"cond": self.cond, "state": self.state, "action": self.action}[kind]
        return module(x) + self._time(timesteps)

    def forward(
        self,
        observations: torch.Tensor,
        timesteps: torch.Tensor,
        actions: torch.Tensor | None = None,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, K, ...) per-step inputs -> interleaved tokens (B, K * tokens_per_step, C)."""
        inputs = {"cond": cond, "state": observations, "action": actions}
        parts = [self._embed(k, inputs[k], timesteps) for k in self.kinds]  # each (B, K, C)
        B, K, C = parts[0].shape
        return torch.stack(parts, dim=2).reshape(B, K * len(parts), C)

    def observe_tokens(
        self, observations: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor | None
    ) -> torch.Tensor:
        """Tokens of one step up to and including the state, (cond_t, s_t): (B, n_pre, C).
        observations (B, obs_dim), timesteps (B,), cond (B, cond_dim) or None."""
        inputs = {"cond": cond, "state": observations}
        kinds = self.kinds[: self.state_index + 1]
        return torch.stack([self._embed(k, inputs[k], timesteps) for k in kinds], dim=1)

    def action_token(self, actions: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """The action token of one step: (B, 1, C)."""
        return self._embed("action", actions, timesteps)[:, None]
