"""Fully connected networks (IQL's value, critic and actor networks; the VAE's halves)."""

from __future__ import annotations

from torch import nn


class MLP(nn.Sequential):
    """``in_dim -> [hidden_dim] * n_hidden -> out_dim`` with ReLU (CORL's IQL: 256 x 2).

    ``layer_norm`` adds a LayerNorm after each hidden linear layer; ``dropout`` after each
    activation. The last layer is linear (no activation).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dim: int = 256,
        n_hidden: int = 2,
        layer_norm: bool = False,
        dropout: float = 0.0,
    ) -> None:
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(n_hidden):
            layers.append(nn.Linear(width, hidden_dim))
            if layer_norm:
                layers.append(nn.LayerNorm(hidden_dim))
            layers.append(nn.ReLU())
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            width = hidden_dim
        layers.append(nn.Linear(width, out_dim))
        super().__init__(*layers)
