"""Stage 2 (optional): a VAE over the guidance model's outputs (paper appendix B, eq. 7).

Trained on the per-step ``guidance`` label column (g_zeta's predictions, raw observation space)
of transition batches, normalised with the observation statistics like the guidance model's
regression. The loss is the negative ELBO with a KL weight (``kl_weight = 1`` is eq. 7):

    loss = mean_g [ -log p_phi(g | z) + kl_weight * KL(q_psi(z | g) || N(0, I)) ]

The latent guidance fed to the D2T2 policy is :meth:`encode`: the posterior mean by default
(deterministic at evaluation), or one sample ``G ~ q_psi(. | g)`` as written in Algorithm 2.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torchmetrics import MeanMetric

from d2t2.conditioning import Token, in_batches
from d2t2.nn import GaussianVAE
from d2t2.stages.common import StageModule


class LatentStage(StageModule):
    data_view = "transitions"
    #: ``latent``: the token of D2T2 (eq. 7); ``latent_target``: the same encoder over the
    #: hindsight targets G_t (what the hindsight variants train on, docs/methods.md)
    #: ``latent_code`` (d2t2-steer's policy column) when the guidance stage made codes
    produces = ("latent", "latent_target", "latent_code")

    def __init__(
        self,
        obs_dim: int,
        latent_dim: int = 8,
        hidden_dim: int = 128,
        n_hidden: int = 2,
        kl_weight: float = 1.0,
        input_column: str = "guidance",
        lr: float = 1e-3,
        grad_clip: float = 0.0,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
    ) -> None:
        super().__init__(obs_dim, grad_clip, obs_mean, obs_std)
        self.save_hyperparameters()
        self.vae = GaussianVAE(obs_dim, latent_dim, hidden_dim, n_hidden)
        self.metrics = nn.ModuleDict(
            {f"{s}_{n}": MeanMetric() for s in ("train", "val") for n in ("loss", "recon", "kl")}
        )

    @torch.no_grad()
    def encode(self, guidance: torch.Tensor, sample: bool = False) -> torch.Tensor:
        """Raw guidance (..., obs_dim) -> latent guidance (..., latent_dim)."""
        return self.vae.encode(self.normalize_observations(guidance), sample=sample)

    def _losses(self, batch) -> dict[str, torch.Tensor]:
        g = self.normalize_observations(batch[self.hparams.input_column])
        log_lik, kl = self.vae.elbo_terms(g)
        recon, kl = -log_lik.mean(), kl.mean()
        return {"loss": recon + self.hparams.kl_weight * kl, "recon": recon, "kl": kl}

    def training_step(self, batch, batch_idx):
        losses = self._losses(batch)
        self.check_finite(losses["loss"])
        for name, value in losses.items():
            self.log_metric("train", name, value, prog_bar=name == "loss")
        return losses["loss"]

    def validation_step(self, batch, batch_idx):
        for name, value in self._losses(batch).items():
            self.log_metric("val", name, value, prog_bar=name == "loss")

    def predict_step(self, batch, batch_idx):
        return self.encode(batch[self.hparams.input_column])

    @property
    def reads(self) -> tuple[str, ...]:
        return (self.hparams.input_column,)

    def _encode_column(self, column: np.ndarray) -> np.ndarray:
        token = Token("latent", {"guidance": None, "latent": self}, check=False)
        rows = torch.from_numpy(np.ascontiguousarray(column))
        return in_batches(lambda r: token.from_guidance(rows[r]), column.shape[0])

    def compute_labels(self, store) -> dict[str, np.ndarray]:
        """``latent``: the encoding of each step's ``guidance`` (eq. 7), computed as the
        evaluation engine computes the D2T2 token (:mod:`d2t2.conditioning`)."""
        return {"latent": self._encode_column(store.labels[self.hparams.input_column])}

    def derive_labels(self, columns: Mapping[str, np.ndarray], store) -> dict[str, np.ndarray]:
        # not cached: G_t follows steering_gamma, not this stage's training
        out = {
            "latent": np.asarray(columns["latent"], dtype=np.float32),
            "latent_target": self._encode_column(store.labels["guidance_target"]),
        }
        if "guidance_code" in store.labels:
            out["latent_code"] = self._encode_column(store.labels["guidance_code"])
        return out

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)
