"""Plain-torch networks (no Lightning): transformers, embeddings, MLPs and the VAE."""

from d2t2.nn.embeddings import StepEmbedding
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
    "GaussianVAE",
    "KVCache",
    "StepEmbedding",
    "TrajectoryTransformer",
    "decay_param_groups",
    "init_weights",
]
