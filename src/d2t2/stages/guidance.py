"""Stage 1: the steering-guidance model g_zeta(s_{t-k:t}) -> G_t (paper eq. 5).

A causal transformer over the window's states (one token per step, plus the timestep
embedding) regresses the relabelled target G_t = s_{j*} of eq. 4 (label column
``guidance_target``, made by :func:`d2t2.data.relabel.guidance_targets`) at every real step:

    min_zeta  mean_{real t} || norm(G_t) - g_zeta(s_{t-k:t}) ||^2 / obs_dim

Prediction happens in *normalised observation space* (``(s - obs_mean) / obs_std`` with the
stage's buffers): the regression is then scale-free across observation dimensions.
:meth:`predict_guidance` and :meth:`observe` return raw observation-space guidance, which is
what the ``guidance`` label column and the policy's conditioning hold.

Ours, for ``d2t2-steer`` (docs/methods.md): ``head="codebook"`` makes g_zeta a *classifier* over
a codebook of steering targets instead of a regression. The codebook is fixed in :meth:`setup`
from the training targets: their distinct normalised rows when there are at most ``n_codes``
(one-hot FrozenLake and gambling: exactly the distinct target states), else ``n_codes``
k-means centres. g_zeta then gives p(code | s_{t-k..t}), a distribution over targets the data
actually pursued from such histories, instead of their mean (which no training target looked
like: docs/methods.md, "Hindsight targets do not fix it either"); the policy is trained on the
codebook entry of its own G_t (label ``guidance_code``), so training and evaluation tokens are
the same finite set. The steering actor (:class:`d2t2.actors.SteeringActor`) picks
among the likely codes by the critic's Q of the action each one makes the policy take; how it
picks is the experiment's ``actor:`` section (:class:`d2t2.config.ActorConfig`), read at
evaluation only, so it is no parameter of this stage.

``weighting="advantage"`` weights each step's loss by ``min(exp(adv_beta * A), adv_max)`` with
A = Q(s_t, a_t) - V(s_t) from the value stage (label columns ``q_value``, ``value``),
standardised over the training data: the advantage-weighted eq. 5 (HIQL's subgoal policy).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics import MeanMetric

from d2t2.conditioning import Token, in_batches, step_tokens
from d2t2.nn import KVCache
from d2t2.stages.common import (
    ADVANTAGE_COLUMNS,
    PARAM_CHOICES,
    TransformerStage,
    advantage_stats,
    advantage_weights,
    last_real,
    masked_mean,
)

HEADS, WEIGHTINGS = (PARAM_CHOICES[k] for k in ("head", "weighting"))
#: rows of the targets k-means reads (a uniform subsample beyond this)
KMEANS_ROWS = 20_000


def build_codebook(targets: np.ndarray, n_codes: int, seed: int = 0) -> np.ndarray:
    """(n, d) normalised targets -> (m, d) codes, m <= n_codes: the distinct rows when there
    are at most ``n_codes`` of them, else Lloyd's k-means (k-means++ start, seeded)."""
    targets = np.asarray(targets, dtype=np.float64)
    distinct = np.unique(np.round(targets, 6), axis=0)
    if len(distinct) <= n_codes:
        return distinct.astype(np.float32)
    rng = np.random.default_rng(seed)
    if len(targets) > KMEANS_ROWS:
        targets = targets[rng.choice(len(targets), KMEANS_ROWS, replace=False)]
    centres = [targets[rng.integers(len(targets))]]
    d2 = ((targets - centres[0]) ** 2).sum(1)
    for _ in range(1, n_codes):
        centres.append(targets[rng.choice(len(targets), p=d2 / d2.sum())])
        d2 = np.minimum(d2, ((targets - centres[-1]) ** 2).sum(1))
    centres = np.stack(centres)
    for _ in range(50):
        assign = ((targets[:, None, :] - centres[None]) ** 2).sum(-1).argmin(1)
        moved = np.stack(
            [
                targets[assign == k].mean(0) if (assign == k).any() else centres[k]
                for k in range(n_codes)
            ]
        )
        if np.allclose(moved, centres, atol=1e-6):
            break
        centres = moved
    return centres.astype(np.float32)


class GuidanceStage(TransformerStage):
    data_view = "windows"
    #: G_t at every step; with ``head="codebook"`` also the codebook entry of each step's own
    #: target (``guidance_code``, what d2t2-steer's policy trains on)
    produces = ("guidance", "guidance_code")

    def __init__(
        self,
        obs_dim: int,
        context_length: int = 20,
        n_embd: int = 128,
        n_layer: int = 3,
        n_head: int = 1,
        dropout: float = 0.1,
        max_timestep: int = 1000,
        target_column: str = "guidance_target",
        head: str = "regression",
        n_codes: int = 32,
        weighting: str = "none",
        adv_beta: float = 1.0,
        adv_max: float = 100.0,
        codebook_seed: int = 0,
        lr: float = 1e-4,
        weight_decay: float = 1e-4,
        warmup_steps: int = 1000,
        grad_clip: float = 0.25,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
    ) -> None:
        super().__init__(obs_dim, grad_clip, obs_mean, obs_std)
        for name, value, allowed in (
            ("head", head, HEADS),
            ("weighting", weighting, WEIGHTINGS),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if head == "codebook" and n_codes < 1:
            raise ValueError(f"n_codes must be >= 1, got {n_codes}")
        self.save_hyperparameters()
        self.model = self.build_transformer(
            action_dim=1, discrete_actions=True, cond_dim=0, use_actions=False
        )
        self.codebook_head = head == "codebook"
        self.head = nn.Linear(n_embd, n_codes if self.codebook_head else obs_dim)
        # the codebook (normalised space) and which of its rows are in use: set in setup()
        size = n_codes if self.codebook_head else 0
        self.register_buffer("codebook", torch.zeros(size, obs_dim))
        self.register_buffer("code_valid", torch.zeros(size, dtype=torch.bool))
        # the data's advantage statistics (weighting="advantage"), set in setup()
        self.register_buffer("adv_stats", torch.tensor([0.0, 1.0]))
        self.register_buffer("setup_done", torch.tensor(False))
        self.metrics = nn.ModuleDict({f"{s}_loss": MeanMetric() for s in ("train", "val")})

    # --- what the data fixes before training --------------------------------------------

    def setup(self, stage: str) -> None:
        super().setup(stage)
        if bool(self.setup_done):
            return
        dm = self.trainer.datamodule
        store = dm.trajectories
        steps = dm.train_steps
        if self.codebook_head:
            targets = torch.from_numpy(store.labels[self.hparams.target_column][steps])
            self.set_codebook(self.normalize_observations(targets.float()).numpy())
        if self.hparams.weighting == "advantage":
            self.adv_stats.copy_(advantage_stats(store.labels, steps))
        self.setup_done.fill_(True)

    @torch.no_grad()
    def set_codebook(self, normalised_targets: np.ndarray) -> None:
        """Fix the codebook from (n, obs_dim) normalised targets (:func:`build_codebook`)."""
        codes = build_codebook(normalised_targets, self.hparams.n_codes, self.hparams.codebook_seed)
        self.codebook.zero_()
        self.code_valid.zero_()
        self.codebook[: len(codes)] = torch.from_numpy(codes)
        self.code_valid[: len(codes)] = True

    def code_index(self, targets_n: torch.Tensor) -> torch.Tensor:
        """Nearest valid code of normalised targets (..., obs_dim) -> (...) int64.

        ``|t - c|^2 = |t|^2 - 2 t.c + |c|^2``: one matrix product instead of a (..., n_codes,
        obs_dim) difference tensor, in fp32 whatever the autocast (a bf16 product would blur
        which code is nearest)."""
        with torch.autocast(targets_n.device.type, enabled=False):
            t, codes = targets_n.float(), self.codebook
            d2 = (t * t).sum(-1, keepdim=True) - 2.0 * t @ codes.T + (codes * codes).sum(-1)
        return d2.masked_fill(~self.code_valid, float("inf")).argmin(-1)

    @torch.no_grad()
    def quantize(self, targets: torch.Tensor) -> torch.Tensor:
        """Raw targets (..., obs_dim) -> their codebook entries, raw space: the policy's
        training column ``guidance_code``."""
        index = self.code_index(self.normalize_observations(targets))
        return self.denormalize_observations(self.codebook[index])

    def codes(self) -> torch.Tensor:
        """Every codebook entry, raw observation space (n_codes, obs_dim); rows that are not
        in use (``code_valid`` False) are placeholders."""
        return self.denormalize_observations(self.codebook)

    def forward(
        self, observations: torch.Tensor, timesteps: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Raw observations (B, K, obs_dim) -> normalised guidance (B, K, obs_dim)."""
        h = self.model(self.normalize_observations(observations), timesteps, mask)
        return self.head(h)

    def _logits(self, out: torch.Tensor) -> torch.Tensor:
        return out.masked_fill(~self.code_valid, -1e9)

    def _weights(self, batch) -> torch.Tensor | None:
        if self.hparams.weighting != "advantage":
            return None
        return advantage_weights(batch, self.adv_stats, self.hparams.adv_beta, self.hparams.adv_max)

    def _loss(self, batch) -> torch.Tensor:
        out = self(batch["observations"], batch["timesteps"], batch["mask"])
        target = self.normalize_observations(batch[self.hparams.target_column])
        if self.codebook_head:
            per_step = F.cross_entropy(
                self._logits(out).transpose(1, 2), self.code_index(target), reduction="none"
            )
        else:
            per_step = ((out - target) ** 2).mean(-1)
        weights = self._weights(batch)
        if weights is not None:
            per_step = per_step * weights
        return masked_mean(per_step, batch["mask"])

    def training_step(self, batch, batch_idx):
        loss = self.check_finite(self._loss(batch))
        self.log_metric("train", "loss", loss, prog_bar=True)
        return loss

    def validation_step(self, batch, batch_idx):
        self.log_metric("val", "loss", self._loss(batch), prog_bar=True)

    @torch.no_grad()
    def predict_guidance(self, batch) -> torch.Tensor:
        """G_t for the step at each window's last real position, raw space: (B, obs_dim); for
        the codebook head the most probable code."""
        pred = last_real(
            self(batch["observations"], batch["timesteps"], batch["mask"]), batch["mask"]
        )
        if self.codebook_head:
            pred = self.codebook[self._logits(pred).argmax(-1)]
        return self.denormalize_observations(pred)

    @torch.no_grad()
    def code_probs(self, batch) -> torch.Tensor:
        """p(code | s_{t-k..t}) at each window's last real position (B, n_codes)."""
        if not self.codebook_head:
            raise ValueError("code_probs needs head='codebook'")
        out = last_real(
            self(batch["observations"], batch["timesteps"], batch["mask"]), batch["mask"]
        )
        return torch.softmax(self._logits(out), -1)

    def predict_step(self, batch, batch_idx):
        return self.predict_guidance(batch)

    @property
    def reads(self) -> tuple[str, ...]:
        advantage = ADVANTAGE_COLUMNS if self.hparams.weighting == "advantage" else ()
        return (self.hparams.target_column, *advantage)

    def derive_labels(self, columns: Mapping[str, np.ndarray], store) -> dict[str, np.ndarray]:
        out = {"guidance": np.asarray(columns["guidance"], dtype=np.float32)}
        if self.codebook_head:
            # not cached: the targets follow steering_gamma, not this stage's training; batched,
            # since the nearest-code search holds (rows, codes, obs_dim) at once
            targets = torch.from_numpy(
                np.ascontiguousarray(store.labels[self.hparams.target_column])
            ).float()
            codes = in_batches(lambda r: self.quantize(targets[r]), store.num_steps)
            out["guidance_code"] = codes.astype(np.float32)
        return out

    def compute_labels(self, store) -> dict[str, np.ndarray]:
        """``guidance``: G_t at every step, from the window ending there - the token the
        evaluation engine computes the same way (:mod:`d2t2.conditioning`)."""
        token = Token("guidance", {"guidance": self})
        return {"guidance": step_tokens(token, store, np.arange(store.num_steps))}

    # --- incremental evaluation (see d2t2.nn.transformer on the cache's window) ----------

    @torch.no_grad()
    def observe(
        self, cache: KVCache, observations: torch.Tensor, timesteps: torch.Tensor
    ) -> torch.Tensor:
        """Append s_t (B, obs_dim) raw, timesteps (B,); returns G_t raw (B, obs_dim)."""
        h = self.model.observe(cache, self.normalize_observations(observations), timesteps)
        out = self.head(h)
        if self.codebook_head:
            out = self.codebook[self._logits(out).argmax(-1)]
        return self.denormalize_observations(out)
