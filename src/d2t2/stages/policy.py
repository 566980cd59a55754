"""Stage 3: the decision-transformer family (paper section 3.2, Algorithm 2).

One model, five conditionings (the token in front of each step's state; each kind's column,
width and normalisation are its record in :data:`d2t2.methods.TOKENS`):

============  ==========================================  ===============================
conditioning  token content (default column)               method
============  ==========================================  ===============================
``rtg``       return-to-go / return_scale (returns_to_go)  DT (Chen et al., 2021)
``value``     V(s_t) / return_scale (value)                VDT (paper section 2.3)
``guidance``  normalised G_t, observation space (guidance) D2T2-n
``latent``    VAE latent of G_t (latent)                   D2T2 (appendix B)
``none``      no token: (state, action) only               BC (transformer)
============  ==========================================  ===============================

Training maximises the likelihood of the dataset actions at every real step (Algorithm 2,
line 4): cross-entropy for discrete actions; for continuous ones squared error of the tanh mean
(``action_loss="mse"``, DT's choice), the Gaussian negative log-likelihood
(``action_loss="gaussian"``, a state-dependent diagonal std), or both apart
(``action_loss="mse_std"``: the mean by squared error, the std by the likelihood of the data's
actions around the mean held fixed - the NLL's own mean weighs each step by 1/std^2 and fits
the low-noise steps at the others' cost; issue 31, docs/methods.md). ``weighting="advantage"`` (ours,
docs/methods.md) weights each step's loss by ``min(exp(adv_beta * A), adv_max)``, A = Q(s_t, a_t)
- V(s_t) from the value stage standardised over the training data: HIQL's advantage-weighted
low-level policy, here conditioned on the step's steering code.

Evaluation. :meth:`predict_action` recomputes a window batch (DT's exact semantics);
:meth:`new_cache` / :meth:`observe` / :meth:`append_action` run one step at a time on the KV
cache (see :mod:`d2t2.nn.transformer` for how its sliding window relates to recomputation).
Conditioning inputs are always given in raw units (rtg in reward units, guidance in
observation space); the stage normalises them with its buffers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics import MeanMetric, MeanSquaredError
from torchmetrics.classification import MulticlassAccuracy

from d2t2.methods import TOKENS, get_token
from d2t2.nn import KVCache
from d2t2.stages.common import (
    ADVANTAGE_COLUMNS,
    PARAM_CHOICES,
    ActionScaling,
    DataFacts,
    TransformerStage,
    advantage_stats,
    advantage_weights,
    last_real,
    masked_mean,
)

#: the token kinds of d2t2.methods.TOKENS (column, width, normalisation of each)
CONDITIONINGS = tuple(TOKENS)
ACTION_LOSSES = ("mse", "gaussian", "mse_std")
#: the losses with a std head
GAUSSIAN_LOSSES = ("gaussian", "mse_std")
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class PolicyStage(TransformerStage):
    data_view = "windows"
    tokens_per_step = 3  # (conditioning, state, action); fewer without a token: an upper bound
    derived_params = (
        *TransformerStage.derived_params,
        "action_dim",
        "discrete_actions",
        "conditioning",
        "conditioning_column",
        "cond_dim",
        "return_scale",
        "action_low",
        "action_high",
    )

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete_actions: bool,
        conditioning: str = "guidance",
        conditioning_column: str | None = None,
        cond_dim: int | None = None,
        context_length: int = 20,
        n_embd: int = 128,
        n_layer: int = 3,
        n_head: int = 1,
        dropout: float = 0.1,
        max_timestep: int = 1000,
        action_loss: str = "mse",
        weighting: str = "none",
        adv_beta: float = 1.0,
        adv_max: float = 100.0,
        lr: float = 1e-4,
        weight_decay: float = 1e-4,
        warmup_steps: int = 1000,
        grad_clip: float = 0.25,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
        return_scale: float | None = None,
        action_low: Sequence[float] | None = None,
        action_high: Sequence[float] | None = None,
    ) -> None:
        super().__init__(obs_dim, grad_clip, obs_mean, obs_std, return_scale)
        if conditioning not in CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {CONDITIONINGS}, got {conditioning!r}")
        token = get_token(conditioning)
        if action_loss not in ACTION_LOSSES:
            raise ValueError(f"action_loss must be one of {ACTION_LOSSES}, got {action_loss!r}")
        if weighting not in PARAM_CHOICES["weighting"]:
            raise ValueError(
                f"weighting must be one of {PARAM_CHOICES['weighting']}, got {weighting!r}"
            )
        if token.width == "latent" and cond_dim is None:
            raise ValueError("conditioning='latent' needs cond_dim (the VAE's latent_dim)")
        if cond_dim is None:
            cond_dim = token.size(obs_dim)
        self.save_hyperparameters()
        self.conditioning = conditioning
        self.token = token
        self.column = conditioning_column or token.column
        self.discrete = discrete_actions
        # continuous actions, as the tokens and the head see them: in [-1, 1] (issue 31)
        self.action_scaling = ActionScaling(action_dim, action_low, action_high)
        self.model = self.build_transformer(
            action_dim,
            discrete_actions,
            cond_dim=0 if token.width == "none" else cond_dim,
            use_actions=True,
        )
        self.action_head = nn.Linear(n_embd, action_dim)  # logits, or the pre-tanh mean
        self.log_std_head = (
            nn.Linear(n_embd, action_dim)
            if not discrete_actions and action_loss in GAUSSIAN_LOSSES
            else None
        )
        if weighting == "advantage":
            # [mean, std] of the training data's advantages, fixed in setup() (std 0: not yet)
            self.register_buffer("adv_stats", torch.zeros(2))
        self.error_name = "action_accuracy" if discrete_actions else "action_mse"
        metrics = {f"{s}_loss": MeanMetric() for s in ("train", "val")}
        for s in ("train", "val"):
            metrics[f"{s}_{self.error_name}"] = (
                MulticlassAccuracy(num_classes=action_dim, average="micro")
                if discrete_actions
                else MeanSquaredError()
            )
        self.metrics = nn.ModuleDict(metrics)

    @classmethod
    def params_from_data(cls, facts: DataFacts, method: Any, upstream: Mapping[str, Any]) -> dict:
        """The method's token and training column; the VAE's latent size for D2T2."""
        params = {
            **super().params_from_data(facts, method, upstream),
            "action_dim": facts.action_dim,
            "discrete_actions": facts.discrete_actions,
            "conditioning": method.token,
            "conditioning_column": method.training_column,
            "return_scale": facts.return_scale,
        }
        if facts.action_low is not None:  # continuous actions (action_bounds)
            params.update(action_low=facts.action_low, action_high=facts.action_high)
        if TOKENS[method.token].width == "latent":
            params["cond_dim"] = int(upstream["latent"].hparams.latent_dim)
        return params

    @classmethod
    def settings_from_data(
        cls, configured: Mapping[str, Any], facts: DataFacts, method: Any = None
    ) -> dict:
        """``action_loss`` where the config is silent: ours' steering actor on continuous
        actions picks among proposals of the Gaussian head (``"gaussian"``, issue 31); every
        other policy keeps DT's squared error of the mean (``"mse"``)."""
        if "action_loss" in configured:
            return {}
        steering = method is not None and method.actor == "steering"
        return {"action_loss": "gaussian" if steering and not facts.discrete_actions else "mse"}

    @property
    def reads(self) -> tuple[str, ...]:
        advantage = ADVANTAGE_COLUMNS if self.hparams.weighting == "advantage" else ()
        return (() if self.column is None else (self.column,)) + advantage

    def setup(self, stage: str) -> None:
        super().setup(stage)
        if self.hparams.weighting == "advantage" and float(self.adv_stats[1]) == 0.0:
            dm = self.trainer.datamodule
            self.adv_stats.copy_(advantage_stats(dm.trajectories.labels, dm.train_steps))

    # --- inputs --------------------------------------------------------------------------

    def normalize_conditioning(self, cond: torch.Tensor) -> torch.Tensor:
        """Raw conditioning -> the token input (..., cond_dim). Scalars (rtg, value) come
        without a trailing dimension: (B, K) in batches, (B,) at evaluation."""
        if self.token.normalisation == "return_scale":
            return (cond / self.return_scale).unsqueeze(-1)
        if self.token.normalisation == "observation":
            return self.normalize_observations(cond)
        return cond  # a VAE latent: already a standardised code

    def _batch_conditioning(self, batch) -> torch.Tensor | None:
        return None if self.column is None else self.normalize_conditioning(batch[self.column])

    def _model_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions as the model reads and predicts them: indices, or scaled to [-1, 1]."""
        return actions if self.discrete else self.action_scaling.normalize(actions)

    # --- model ---------------------------------------------------------------------------

    def forward(self, batch) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Window batch -> action head outputs at every step: logits (B, K, n) or tanh mean
        (B, K, A), and the log-std (B, K, A) for the Gaussian loss (else None)."""
        h = self.model(
            self.normalize_observations(batch["observations"]),
            batch["timesteps"],
            batch["mask"],
            actions=self._model_actions(batch["actions"]),
            cond=self._batch_conditioning(batch),
        )  # (B, K, C)
        return self._heads(h)

    def _heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        out = self.action_head(h)
        if self.discrete:
            return out, None
        log_std = None
        if self.log_std_head is not None:
            log_std = self.log_std_head(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return torch.tanh(out), log_std

    def _action(self, out: torch.Tensor) -> torch.Tensor:
        """The head's greedy action in the dataset's units."""
        return out.argmax(-1) if self.discrete else self.action_scaling.denormalize(out)

    def step_losses(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Each step's action loss (B, K), advantage-weighted when ``weighting="advantage"``,
        and the head's output (logits or tanh mean)."""
        out, log_std = self(batch)
        actions = batch["actions"]
        if self.discrete:
            per_step = F.cross_entropy(out.transpose(1, 2), actions, reduction="none")  # (B, K)
        else:
            actions = self._model_actions(actions.reshape(out.shape))
            if log_std is None:
                per_step = ((out - actions) ** 2).mean(-1)
            elif self.hparams.action_loss == "gaussian":
                dist = torch.distributions.Normal(out, log_std.exp(), validate_args=False)
                per_step = -dist.log_prob(actions).sum(-1)
            else:  # mse_std
                dist = torch.distributions.Normal(out.detach(), log_std.exp(), validate_args=False)
                per_step = ((out - actions) ** 2).mean(-1) - dist.log_prob(actions).sum(-1)
        if self.hparams.weighting == "advantage":
            per_step = per_step * advantage_weights(
                batch, self.adv_stats, self.hparams.adv_beta, self.hparams.adv_max
            )
        return per_step, out

    def _loss(self, batch, split: str) -> torch.Tensor:
        per_step, out = self.step_losses(batch)
        mask = batch["mask"]
        loss = masked_mean(per_step, mask)
        if split == "train":
            self.check_finite(loss)
        self.log_metric(split, "loss", loss, prog_bar=True)
        actions = batch["actions"] if self.discrete else batch["actions"].reshape(out.shape)
        self.log_metric(split, self.error_name, self._action(out)[mask], actions[mask])
        return loss

    def training_step(self, batch, batch_idx):
        return self._loss(batch, "train")

    def validation_step(self, batch, batch_idx):
        self._loss(batch, "val")

    # --- evaluation ----------------------------------------------------------------------

    @torch.no_grad()
    def predict_action(self, batch) -> torch.Tensor:
        """The action for the step at each window's last real position: (B,) discrete
        (greedy), (B, A) continuous (the mean, in [-1, 1])."""
        out, _ = self(batch)
        return self._action(last_real(out, batch["mask"]))

    @torch.no_grad()
    def action_probs(self, batch) -> torch.Tensor:
        """Discrete actions: pi(a | window) at each window's last real position (B, n)."""
        if not self.hparams.discrete_actions:
            raise ValueError("action_probs needs discrete actions")
        logits, _ = self(batch)
        return torch.softmax(last_real(logits, batch["mask"]), -1)

    @property
    def stochastic(self) -> bool:
        """Continuous actions with the Gaussian head (``action_loss="gaussian"``)."""
        return self.log_std_head is not None

    @torch.no_grad()
    def action_gaussian(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian head's mean and std at each window's last real position, each (B, A),
        in the model's [-1, 1] units (:attr:`action_scaling` maps them to the dataset's)."""
        if not self.stochastic:
            raise ValueError("action_gaussian needs continuous actions and action_loss='gaussian'")
        mean, log_std = self(batch)
        return last_real(mean, batch["mask"]), last_real(log_std, batch["mask"]).exp()

    def predict_step(self, batch, batch_idx):
        return self.predict_action(batch)

    @torch.no_grad()
    def observe(
        self,
        cache: KVCache,
        observations: torch.Tensor,
        timesteps: torch.Tensor,
        conditioning: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Append step t's (cond_t, s_t) and return a_t: observations (B, obs_dim) raw,
        timesteps (B,), conditioning raw (B,) for rtg/value or (B, d); None for ``none``.
        Call :meth:`append_action` with the action actually taken before the next step."""
        cond = None if conditioning is None else self.normalize_conditioning(conditioning)
        h = self.model.observe(cache, self.normalize_observations(observations), timesteps, cond)
        return self._action(self._heads(h)[0])

    @torch.no_grad()
    def append_action(self, cache: KVCache, actions: torch.Tensor, timesteps: torch.Tensor) -> None:
        self.model.append_action(cache, self._model_actions(actions), timesteps)
