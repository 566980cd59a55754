"""An ensemble of critics (IQL's twins, or more) and the two numbers read from it: its lower
bound and its spread (docs/methods.md, "Ours"; d2t2.stages.value, "Critic ensemble")."""

from __future__ import annotations

import torch
from torch import nn

from d2t2.nn.mlp import MLP


class CriticEnsemble(nn.Module):
    """``n`` critics (2: IQL's twins). Discrete actions: each outputs Q(s, .) for every action;
    continuous: Q(s, a) from the concatenated input.

    The ensemble's estimate is its lower confidence bound, mean - std over the critics
    (population std): for two critics exactly min(Q_1, Q_2), IQL's twin minimum, so ``n`` 2 is
    IQL as written; more critics estimate the same spread from more draws instead of one
    difference (the steering actor's band, :class:`d2t2.actors.SteeringActor`)."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete: bool,
        hidden_dim: int,
        n_hidden: int,
        n: int = 2,
    ):
        super().__init__()
        if n < 2:
            raise ValueError(f"n_critics must be at least 2, got {n}")
        self.discrete = discrete
        in_dim, out_dim = (obs_dim, action_dim) if discrete else (obs_dim + action_dim, 1)
        # q1 and q2 by name, so that twin checkpoints load and draw their weights as before
        self.q1 = MLP(in_dim, out_dim, hidden_dim, n_hidden)
        self.q2 = MLP(in_dim, out_dim, hidden_dim, n_hidden)
        self.more = nn.ModuleList(MLP(in_dim, out_dim, hidden_dim, n_hidden) for _ in range(n - 2))

    @property
    def critics(self) -> list[nn.Module]:
        return [self.q1, self.q2, *self.more]

    def every(self, obs: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        """Every critic's Q: (n, B) of the given actions, or, discrete actions with ``actions``
        None, (n, B, actions) for every action at once."""
        if self.discrete:
            q = torch.stack([critic(obs) for critic in self.critics])
            if actions is None:
                return q
            index = actions.long()[None, :, None].expand(len(q), -1, 1)
            return q.gather(2, index)[..., 0]
        x = torch.cat([obs, actions.reshape(obs.shape[0], -1)], dim=-1)
        return torch.stack([critic(x)[:, 0] for critic in self.critics])

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return lower_bound(self.every(obs, actions))


def lower_bound(q: torch.Tensor) -> torch.Tensor:
    """The ensemble's estimate from every critic's Q (critics first): mean - std, which is
    min(Q_1, Q_2) for two."""
    if len(q) == 2:  # bitwise IQL's minimum, not a float's rounding away from it
        return torch.minimum(q[0], q[1])
    return q.mean(0) - q.std(0, correction=0)


def spread(q: torch.Tensor) -> torch.Tensor:
    """Twice the critics' std (population): |Q_1 - Q_2| for two - how little the data pins Q."""
    if len(q) == 2:
        return (q[0] - q[1]).abs()
    return 2.0 * q.std(0, correction=0)
