"""Gaussian VAE over the guidance model's outputs (paper appendix B, eq. 7).

Encoder q_psi(z | g) = N(mu_psi(g), diag sigma_psi(g)^2), decoder p_phi(g | z) =
N(mu_phi(z), diag sigma_phi(z)^2), prior p(z) = N(0, I). Training maximises the ELBO

    E_q[log p_phi(g | z)] - KL(q_psi(z | g) || p(z)),

estimated with one reparameterised sample. Eq. 7 prints the KL as KL(p(z) || q_psi); we use the
standard direction of Kingma & Welling (2013), which the paper cites, and which has the closed
form below.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from d2t2.nn.mlp import MLP

# Log-variances are clamped so exp() stays finite and the likelihood cannot collapse to a spike.
LOGVAR_MIN, LOGVAR_MAX = -10.0, 5.0


class GaussianVAE(nn.Module):
    def __init__(
        self, data_dim: int, latent_dim: int, hidden_dim: int = 64, n_hidden: int = 2
    ) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = MLP(data_dim, 2 * latent_dim, hidden_dim, n_hidden)
        self.decoder = MLP(latent_dim, 2 * data_dim, hidden_dim, n_hidden)

    @staticmethod
    def _split(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, logvar = out.chunk(2, dim=-1)
        return mean, logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)

    def posterior(self, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q_psi(z | g): mean and log-variance, each (B, latent_dim)."""
        return self._split(self.encoder(g))

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p_phi(g | z): mean and log-variance, each (B, data_dim)."""
        return self._split(self.decoder(z))

    def encode(self, g: torch.Tensor, sample: bool = False) -> torch.Tensor:
        """The latent guidance: the posterior mean, or one sample ``G ~ q_psi(. | g)``."""
        mean, logvar = self.posterior(g)
        if not sample:
            return mean
        return mean + torch.randn_like(mean) * (0.5 * logvar).exp()

    def elbo_terms(self, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample ``log p_phi(g | z)`` (z reparameterised from q) and
        ``KL(q_psi(z | g) || N(0, I))``, each (B,). ELBO (eq. 7) = first - second."""
        mean_z, logvar_z = self.posterior(g)
        z = mean_z + torch.randn_like(mean_z) * (0.5 * logvar_z).exp()
        mean_g, logvar_g = self.decode(z)
        log_lik = -0.5 * (
            (g - mean_g) ** 2 / logvar_g.exp() + logvar_g + math.log(2 * math.pi)
        ).sum(-1)
        kl = 0.5 * (mean_z**2 + logvar_z.exp() - 1.0 - logvar_z).sum(-1)
        return log_lik, kl
