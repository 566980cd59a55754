"""What every stage shares: normalisation buffers, finiteness checks, optimisers, denormals.

Normalisation. Each stage holds the statistics deployment needs as registered buffers
(``obs_mean``, ``obs_std``, ``return_scale``), so a ``state_dict`` or checkpoint is
self-contained. They are filled once, in ``setup``, from the attached data module
(``observation_stats() -> (mean, std)`` and ``return_scale() -> float`` of
:class:`d2t2.data.TrajectoryDataModule`), unless they were passed to the constructor or already
loaded from a checkpoint (``stats_ready``), so resuming or fine-tuning never silently swaps
them.

What a stage owns (the pipeline reads it, never branches on a stage's name):
``derived_params`` (constructor arguments the data and the method decide, refused in configs) and
:meth:`StageModule.params_from_data`, :meth:`~StageModule.budget` (how a config's ``max_steps``
becomes the Trainer's), :meth:`~StageModule.param_problems` (value ranges), ``produces`` and
:meth:`~StageModule.compute_labels` / :meth:`~StageModule.derive_labels` (the label columns it
gives later stages, with ``label_settings`` the run settings they follow), and
:attr:`~StageModule.reads` (the label columns its batches carry).

Divergence. A non-finite loss raises :class:`TrainingDivergedError` *before* the optimiser
step. Lightning's checkpoint callback saves only at the end of a step or epoch, so the last
checkpoint on disk stays the last good one (``tests/test_stages.py`` checks this).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_warn

from d2t2.errors import D2T2Error
from d2t2.nn import KVCache, TrajectoryTransformer, decay_param_groups


@dataclass(frozen=True)
class DataFacts:
    """What the data decides about a stage: sizes, spaces and normalisation statistics."""

    obs_dim: int
    action_dim: int
    discrete_actions: bool
    obs_mean: list[float]
    obs_std: list[float]
    return_scale: float
    context_length: int  # data.context_length, the one window length
    max_timestep: int  # longest episode + 1
    horizon: int = 0  # the evaluation env's time limit, else the longest episode
    return_min: float = 0.0  # the lowest and highest episode return of the training episodes
    return_max: float = 0.0
    #: every reward is 0 or one positive value: a goal-reaching task (FrozenLake, PointMaze)
    binary_rewards: bool = False
    #: continuous actions: the bounds the networks map to [-1, 1] (:func:`action_bounds`);
    #: None for discrete ones
    action_low: list[float] | None = None
    action_high: list[float] | None = None

    @property
    def return_spread(self) -> float:
        return self.return_max - self.return_min


def action_bounds(space_low, space_high, actions: np.ndarray) -> tuple[list, list]:
    """The per-column bounds continuous actions are scaled from to [-1, 1] in training: the
    action space's where finite, else the data's own range (a column with no range gets width
    2 around its value)."""
    low = np.asarray(space_low, dtype=np.float64).reshape(-1)
    high = np.asarray(space_high, dtype=np.float64).reshape(-1)
    flat = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    if flat.size:
        low = np.where(np.isfinite(low), low, flat.min(0))
        high = np.where(np.isfinite(high), high, flat.max(0))
    else:
        low, high = np.where(np.isfinite(low), low, -1.0), np.where(np.isfinite(high), high, 1.0)
    flat_range = high - low <= 1e-8
    low, high = np.where(flat_range, low - 1.0, low), np.where(flat_range, high + 1.0, high)
    return low.tolist(), high.tolist()


class ActionScaling(torch.nn.Module):
    """Continuous actions to [-1, 1] and back: a = center + half_width * u (issue 31). The
    tanh heads of the policy and of IQL's actor cover [-1, 1] only, and the critics train best
    on inputs of order one. Identity when no bounds are given (discrete actions, stages saved
    before issue 31); its tensors are not in the state dict, the bounds live in the stage's
    hyperparameters (and so in every bundle). Bounds of [-1, 1] scale exactly by 1."""

    def __init__(self, action_dim: int, low=None, high=None) -> None:
        super().__init__()
        self.identity = low is None or high is None
        low_t = torch.full((action_dim,), -1.0) if self.identity else torch.as_tensor(low)
        high_t = torch.full((action_dim,), 1.0) if self.identity else torch.as_tensor(high)
        self.register_buffer("center", ((high_t + low_t) / 2).float(), persistent=False)
        self.register_buffer("half_width", ((high_t - low_t) / 2).float(), persistent=False)

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw actions (..., A) -> [-1, 1]."""
        if self.identity:
            return actions
        return (actions - self.center) / self.half_width

    def denormalize(self, actions: torch.Tensor) -> torch.Tensor:
        """[-1, 1] (..., A) -> the dataset's units."""
        if self.identity:
            return actions
        return self.center + self.half_width * actions


def _positive(x: Any) -> bool:
    return x is not None and x > 0


#: Value ranges of the stage hyperparameters, by name (a name means the same in every stage).
PARAM_RULES: dict[str, tuple[Any, str]] = {
    "lr": (_positive, "must be > 0"),
    "weight_decay": (lambda x: x >= 0, "must be >= 0"),
    "warmup_steps": (lambda x: x >= 0, "must be >= 0"),
    "grad_clip": (lambda x: x >= 0, "must be >= 0 (0 = off)"),
    "dropout": (lambda x: 0 <= x < 1, "must be in [0, 1)"),
    "n_embd": (_positive, "must be >= 1"),
    "n_layer": (_positive, "must be >= 1"),
    "n_head": (_positive, "must be >= 1"),
    "hidden_dim": (_positive, "must be >= 1"),
    "n_hidden": (lambda x: x >= 0, "must be >= 0"),
    "latent_dim": (_positive, "must be >= 1"),
    "kl_weight": (lambda x: x >= 0, "must be >= 0"),
    "gamma": (lambda x: 0 < x <= 1, "must be in (0, 1]"),
    "expectile": (lambda x: 0 < x < 1, "must be in (0, 1)"),
    "beta": (lambda x: x >= 0, "must be >= 0"),
    "tau": (lambda x: 0 < x <= 1, "must be in (0, 1]"),
    "reward_scale": (_positive, "must be > 0"),
    "context_length": (_positive, "must be >= 1"),
    "max_timestep": (_positive, "must be >= 1"),
    "max_updates": (lambda x: x is None or x >= 1, "must be >= 1"),
    "horizon": (lambda x: x is None or x >= 1, "must be >= 1"),
    # ours (the steering guidance stage)
    "n_codes": (_positive, "must be >= 1"),
    "adv_beta": (lambda x: x >= 0, "must be >= 0"),
    "adv_max": (_positive, "must be > 0"),
}
#: Parameters that take one of a few names, by name.
PARAM_CHOICES: dict[str, tuple[str, ...]] = {
    "head": ("regression", "codebook"),
    "weighting": ("none", "advantage"),
}


class TrainingDivergedError(D2T2Error):
    """A loss became NaN or infinite: lower the learning rate, enable gradient clipping or
    check the data. Nothing was saved over the last good checkpoint."""


def constructor_defaults(stage_cls) -> dict[str, Any]:
    """The constructor arguments a stage class gives a value of its own, with those values."""
    return {
        name: p.default
        for name, p in inspect.signature(stage_cls.__init__).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


def check_finite(loss: torch.Tensor, what: str, update: int) -> torch.Tensor:
    """Return ``loss`` if finite, else raise :class:`TrainingDivergedError`.

    (One host sync per call: negligible next to a transformer step, and the only way to stop
    before the optimiser applies a NaN gradient.)"""
    if not bool(torch.isfinite(loss)):
        raise TrainingDivergedError(
            f"{what} became {loss.item()} at update {update}: training diverged (lower the "
            "learning rate, enable gradient clipping or check the data); the last checkpoint "
            "on disk is from before this update"
        )
    return loss


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (B, K) over the real steps (mask True)."""
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


#: the value stage's label columns an advantage weighting reads
ADVANTAGE_COLUMNS = ("q_value", "value")


def advantage_stats(labels: Mapping[str, np.ndarray], steps: np.ndarray) -> torch.Tensor:
    """[mean, std] of A_t = Q(s_t, a_t) - V(s_t) (the value stage's ``q_value`` and ``value``
    labels) over the training ``steps``: the standardisation of :func:`advantage_weights`."""
    adv = labels["q_value"][steps] - labels["value"][steps]
    return torch.tensor([float(adv.mean()), float(adv.std()) + 1e-8])


def advantage_weights(batch, stats: torch.Tensor, beta: float, clip: float) -> torch.Tensor:
    """Per-step loss weights ``min(exp(beta * A), clip)`` (B, K), A standardised by ``stats``
    (:func:`advantage_stats`): AWR's and HIQL's advantage weighting, also what IQL's actor uses
    (its A unstandardised)."""
    mean, std = stats
    adv = (batch["q_value"] - batch["value"] - mean) / std
    return torch.exp(beta * adv).clamp(max=clip)


def fused_kernel(module: torch.nn.Module) -> dict[str, bool]:
    """Adam(W)'s implementation for ``module``'s parameters: torch's fused kernel (one pass
    over every tensor) on the CPU and CUDA, else the foreach one. On these small models the
    foreach step's per-tensor bookkeeping (a host read of every tensor's step count) cost ~10-15%
    of a critic update (docs/benchmarks.md, "Per-update cost"). Under mixed precision Lightning
    refuses to clip a fused optimizer's gradients (it would unscale them itself): foreach."""
    devices = {p.device.type for p in module.parameters()}
    trainer = getattr(module, "_trainer", None)
    mixed = "mixed" in str(getattr(trainer, "precision", ""))
    return {"fused": True} if devices <= {"cpu", "cuda"} and not mixed else {"foreach": True}


def adamw_with_warmup(
    module: torch.nn.Module, lr: float, weight_decay: float, warmup_steps: int
) -> dict:
    """AdamW (decay only on >= 2-D weights) with a linear warmup to ``lr`` over
    ``warmup_steps`` optimiser steps, then constant (the DT recipe), for configure_optimizers."""
    optimizer = torch.optim.AdamW(
        decay_param_groups(module, weight_decay), lr=lr, **fused_kernel(module)
    )
    warmup = max(1, warmup_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: min(1.0, (step + 1) / warmup)
    )
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


class StageModule(L.LightningModule):
    """Base of the four stages. Subclasses set ``data_view`` and call ``save_hyperparameters``.

    ``grad_clip`` (max gradient norm, 0 = off) is applied by :meth:`configure_gradient_clipping`
    under automatic optimisation when the Trainer sets none, and by the value stage's manual
    steps, so the one setting lives in the stage's config (and its checkpoint).
    """

    data_view: str = "windows"
    #: constructor arguments the pipeline fills from the data and the method (refused in configs)
    derived_params: ClassVar[tuple[str, ...]] = ("obs_dim", "obs_mean", "obs_std")
    #: label columns this stage gives the stages after it
    produces: ClassVar[tuple[str, ...]] = ()
    #: experiment settings (``ExperimentConfig`` fields) its :meth:`derive_labels` follows;
    #: the pipeline passes exactly these, and they stay out of the stage's cache key
    label_settings: ClassVar[tuple[str, ...]] = ()
    #: trains under bf16 mixed precision when the run resolves ``precision`` to bf16
    #: (d2t2.pipeline.run.apply_precision); the transformers do, the small MLP stages do not
    mixed_precision: ClassVar[bool] = False
    #: False: the stage clips gradients in its own manual optimiser steps, not the Trainer
    trainer_clips_gradients: ClassVar[bool] = True

    def __init__(
        self,
        obs_dim: int,
        grad_clip: float = 0.0,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
        return_scale: float | None = None,
    ) -> None:
        super().__init__()
        self.grad_clip = grad_clip
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("return_scale", torch.tensor(1.0))
        self.register_buffer("stats_ready", torch.tensor(False))
        if obs_mean is not None or obs_std is not None or return_scale is not None:
            self.set_normalization(obs_mean, obs_std, return_scale)

    # --- what the pipeline reads ----------------------------------------------------------

    @classmethod
    def params_from_data(cls, facts: DataFacts, method: Any, upstream: Mapping[str, Any]) -> dict:
        """The derived constructor arguments (``method`` is the :class:`d2t2.methods.Method`,
        ``upstream`` the trained modules of the stages before this one, by stage name)."""
        return {"obs_dim": facts.obs_dim, "obs_mean": facts.obs_mean, "obs_std": facts.obs_std}

    @classmethod
    def settings_from_data(
        cls, configured: Mapping[str, Any], facts: DataFacts, method: Any = None
    ) -> dict:
        """Hyperparameters the config left out that a documented rule sets from the data (and
        the method, a :class:`d2t2.methods.Method`) and the ones it did set (ValueStage:
        "Settings from the data"; PolicyStage: the action loss); the config always wins, and
        the result is among the stage's recorded params. None by default."""
        return {}

    @classmethod
    def budget(cls, max_steps: int) -> tuple[dict[str, Any], int]:
        """A config's ``trainer.max_steps`` -> (extra constructor args, the Trainer's
        ``max_steps``). One batch is one update for every stage but IQL (see ValueStage)."""
        return {}, int(max_steps)

    @classmethod
    def param_problems(cls, params: Mapping[str, Any]) -> dict[str, str]:
        """``{name: what is wrong}`` for hyperparameters out of range (:data:`PARAM_RULES`)."""
        out = {}
        for name, value in params.items():
            choices = PARAM_CHOICES.get(name)
            if choices is not None and value not in choices:
                out[name] = f"must be one of {', '.join(choices)}, got {value!r}"
                continue
            rule = PARAM_RULES.get(name)
            if rule is None or value is None or isinstance(value, bool):
                continue
            check, message = rule
            try:
                ok = bool(check(value)) and (not isinstance(value, float) or math.isfinite(value))
            except TypeError:
                ok = False
            if not ok:
                out[name] = f"{message}, got {value!r}"
        n_embd, n_head = params.get("n_embd"), params.get("n_head")
        if not out and n_embd and n_head and n_embd % n_head:
            out["n_head"] = f"must divide n_embd={n_embd}, got {n_head}"
        return out

    @classmethod
    def memory_estimate(cls, params: Mapping[str, Any], batch_size: int) -> dict[str, float]:
        """The largest allocations of training this stage on batches of ``batch_size``, in
        bytes (d2t2.memory checks them before training): the weights, their gradients and
        Adam's two moments, four fp32 copies of the parameters counted on torch's meta device
        (nothing allocated), and each layer's outputs for the batch with their gradients."""
        with torch.device("meta"):
            module = cls(**params)
        count = sum(p.numel() for p in module.parameters())
        # every layer's output, kept for the backward pass and matched by its gradient
        widths = sum(m.out_features for m in module.modules() if isinstance(m, torch.nn.Linear))
        return {
            "parameters, gradients and Adam state": 16.0 * count,
            "activations": 16.0 * float(batch_size) * (widths + 4 * int(params["obs_dim"])),
        }

    @property
    def reads(self) -> tuple[str, ...]:
        """The label columns this stage's batches must carry."""
        return ()

    def compute_labels(self, store) -> dict[str, np.ndarray]:
        """The columns this trained stage computes over every step of ``store`` (a
        :class:`~d2t2.data.Trajectories`); cached beside the stage's weights."""
        return {}

    def derive_labels(
        self, columns: Mapping[str, np.ndarray], store, **settings: Any
    ) -> dict[str, np.ndarray]:
        """The label columns attached for later stages, from the cached ``columns`` and cheap
        recomputations that depend on run settings rather than on training: ``settings`` are
        the experiment settings the class names in :attr:`label_settings`."""
        return {name: np.asarray(columns[name], dtype=np.float32) for name in self.produces}

    # --- normalisation -------------------------------------------------------------------

    @torch.no_grad()
    def set_normalization(
        self,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
        return_scale: float | None = None,
    ) -> None:
        """Fix the statistics (missing ones keep their identity defaults)."""
        if obs_mean is not None:
            self.obs_mean.copy_(torch.as_tensor(obs_mean, dtype=torch.float32))
        if obs_std is not None:
            std = torch.as_tensor(obs_std, dtype=torch.float32)
            # A constant column (std ~ 0) is left unscaled rather than blown up.
            self.obs_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
        if return_scale is not None:
            if not (math.isfinite(return_scale) and return_scale > 0):
                raise ValueError(f"return_scale must be a positive number, got {return_scale}")
            self.return_scale.fill_(return_scale)
        self.stats_ready.fill_(True)

    def setup(self, stage: str) -> None:
        if bool(self.stats_ready):
            return
        dm = self.trainer.datamodule
        if dm is None or not hasattr(dm, "observation_stats"):
            rank_zero_warn(
                f"{type(self).__name__}: no data module with observation_stats(); training "
                "on unnormalised observations (pass obs_mean/obs_std to set them)"
            )
            return
        mean, std = dm.observation_stats()
        scale = dm.return_scale() if hasattr(dm, "return_scale") else None
        self.set_normalization(mean, std, scale)

    def normalize_observations(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.obs_mean) / self.obs_std

    def denormalize_observations(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.obs_std + self.obs_mean

    # --- training plumbing ---------------------------------------------------------------

    def on_fit_start(self) -> None:
        # Adam's second moments go denormal on CPUs and make elementwise ops several times
        # slower; flushing them to zero changes nothing measurable in the losses.
        torch.set_flush_denormal(True)

    def configure_gradient_clipping(
        self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None
    ) -> None:
        if gradient_clip_val is None and self.grad_clip > 0:
            gradient_clip_val, gradient_clip_algorithm = self.grad_clip, "norm"
        self.clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)

    def log_metric(self, split: str, name: str, *inputs: torch.Tensor, prog_bar: bool = False):
        """Update ``self.metrics[f"{split}_{name}"]`` (a torchmetrics Metric), logged as
        ``split/name`` per epoch; training also logs the batch value of scalar metrics as
        ``train/name_step`` every ``Trainer.log_every_n_steps`` steps.

        Cost: each ``self.log`` call costs ~1 ms of Lightning bookkeeping, and ``on_step``
        logging of a Metric needs ``Metric.forward`` (a state deep-copy): on small models that
        was over half the step time. So the Metric object is handed to ``self.log`` once per
        epoch (Lightning computes and resets it at epoch end; every update counts) and the
        step values are throttled.
        """
        metric = self.metrics[f"{split}_{name}"]
        inputs = tuple(x.detach() for x in inputs)
        metric.update(*inputs)
        key = f"{split}/{name}"
        if key not in self._logged_this_epoch:
            self._logged_this_epoch.add(key)
            self.log(key, metric, on_step=False, on_epoch=True, prog_bar=prog_bar)
        every = max(self.trainer.log_every_n_steps, 1)
        if split == "train" and len(inputs) == 1 and self.global_step % every == 0:
            self.log(f"{key}_step", inputs[0], on_step=True, on_epoch=False)

    @property
    def _logged_this_epoch(self) -> set[str]:
        if not hasattr(self, "_logged_keys"):
            self._logged_keys: set[str] = set()
        return self._logged_keys

    def on_train_epoch_start(self) -> None:
        self._logged_this_epoch.clear()

    def on_validation_epoch_start(self) -> None:
        self._logged_this_epoch.difference_update(
            {k for k in self._logged_this_epoch if k.startswith("val/")}
        )

    def check_finite(self, loss: torch.Tensor, what: str = "loss") -> torch.Tensor:
        return check_finite(loss, f"{type(self).__name__} {what}", self.global_step)


def last_real(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (B, K, ...) at each row's last real position (mask (B, K)): (B, ...). With the data
    module's left padding this is position K-1, the step the window was sampled for."""
    K = mask.shape[1]
    index = K - 1 - mask.flip(1).to(torch.uint8).argmax(1)  # (B,)
    return x[torch.arange(x.shape[0], device=x.device), index]


class TransformerStage(StageModule):
    """Shared by the guidance and policy stages: the trajectory transformer built from the
    common hyperparameters (``n_embd``, ``n_layer``, ``n_head``, ``dropout``; the window
    ``context_length`` and ``max_timestep`` from the data), AdamW + warmup over the whole module
    (``lr``, ``weight_decay``, ``warmup_steps``) and the KV cache for incremental evaluation."""

    derived_params = (*StageModule.derived_params, "context_length", "max_timestep")
    mixed_precision = True

    @classmethod
    def params_from_data(cls, facts: DataFacts, method: Any, upstream: Mapping[str, Any]) -> dict:
        return {
            **super().params_from_data(facts, method, upstream),
            "context_length": facts.context_length,
            "max_timestep": facts.max_timestep,
        }

    #: tokens per step of the trajectory (state; plus action and conditioning for the policy)
    tokens_per_step: ClassVar[int] = 1

    @classmethod
    def memory_estimate(cls, params: Mapping[str, Any], batch_size: int) -> dict[str, float]:
        """Counted, not built (a 10^5-layer config would take minutes even on the meta device):
        ~12 d^2 weights per block plus the embeddings, four fp32 copies of them for training;
        each block's saved activations, 68 bytes per token and channel in fp32 (Korthikanti et
        al., 2022, eq. 2 at 4-byte floats), and its attention scores and band mask over the
        L = K x tokens-per-step tokens of a window (20 bytes per head and token pair)."""
        hp = {**constructor_defaults(cls), **params}
        d, layers, heads = int(hp["n_embd"]), int(hp["n_layer"]), int(hp["n_head"])
        tokens = float(hp["context_length"]) * cls.tokens_per_step
        b = float(batch_size)
        embeddings = (int(hp["max_timestep"]) + 4 * int(hp["obs_dim"]) + 64) * d
        return {
            "parameters, gradients and Adam state": 16.0 * (12.0 * layers * d * d + embeddings),
            "activations": 68.0 * layers * b * tokens * d,
            "attention scores and mask": (20.0 * heads * layers + 1.0) * b * tokens * tokens,
        }

    def build_transformer(
        self, action_dim: int, discrete_actions: bool, cond_dim: int, use_actions: bool
    ) -> TrajectoryTransformer:
        hp = self.hparams
        return TrajectoryTransformer(
            hp.obs_dim,
            action_dim,
            discrete_actions,
            cond_dim=cond_dim,
            use_actions=use_actions,
            context_length=hp.context_length,
            n_embd=hp.n_embd,
            n_layer=hp.n_layer,
            n_head=hp.n_head,
            dropout=hp.dropout,
            max_timestep=hp.max_timestep,
        )

    def configure_optimizers(self):
        hp = self.hparams
        return adamw_with_warmup(self, hp.lr, hp.weight_decay, hp.warmup_steps)

    def new_cache(self) -> KVCache:
        return self.model.new_cache()
