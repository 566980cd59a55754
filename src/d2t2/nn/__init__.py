"""Plain-torch networks (no Lightning): transformers, embeddings, MLPs and the VAE."""

from d2t2.nn.embeddings import StepEmbedding
from d2t2.nn.ensemble import CriticEnsemble, lower_bound, spread
from d2t2.nn.mlp import MLP
from d2t2.nn.transformer import (
    CausalTransformer,
    KVCache,
    TrajectoryTransformer,
    decay_param_groups,
    init_weights,
)
from d2t2.nn.vae import GaussianVAE

__all__ = [
    "MLP",
    "CausalTransformer",
    "CriticEnsemble",
    "GaussianVAE",
    "KVCache",
    "StepEmbedding",
    "TrajectoryTransformer",
    "decay_param_groups",
    "init_weights",
    "lower_bound",
    "spread",
]
