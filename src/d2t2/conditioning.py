"""The policy's conditioning token: one implementation of each kind, for training labels,
rollouts and serving.

A mismatch between the token a policy is trained on and the one it sees at evaluation is the
failure that matters most in this method family, so every path computes it here:

* **training labels** - :func:`step_tokens` over every step of the dataset gives the label
  columns ``guidance`` (g_zeta's prediction, eq. 5) and ``latent`` (its VAE encoding, eq. 7);
* **rollouts** - :class:`Token` on the actor's window of the last steps (or
  :meth:`Token.from_guidance` on the output of g_zeta's KV cache) gives the current step's token;
* **serving** - :func:`step_tokens` over the histories of a predict call, at every step of the
  policy's window.

A token is always a function of a window that ends at the step it is for, as the policy sees it
at that step: ``observations``, ``timesteps`` and ``mask`` (left-padded, see
:mod:`d2t2.data.windows`), plus ``returns_to_go`` for DT: the hindsight return-to-go R_t
(eq. 2) in training, the target minus the rewards received so far at evaluation - the two agree
exactly when the target is the episode's own return. Values are raw (reward units, observation
space); the policy stage normalises them.

==========  ===================================  ========================================
kind        token at step t                       modules it reads
==========  ===================================  ========================================
``none``    none                                  -
``rtg``     R_t = target - sum_{i<t} r_i          -
``value``   V(s_t) (IQL, expectile)               ``value``
``guidance`` G_t = g_zeta(s_{t-k+1..t}) (eq. 5)    ``guidance``
``latent``  posterior mean of q(z | G_t) (eq. 7)  ``guidance``, ``latent``
==========  ===================================  ========================================
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from d2t2.data.windows import gather_windows
from d2t2.errors import ModelError
from d2t2.methods import get_token

#: Rows per forward pass when a token is computed for many steps at once.
TOKEN_BATCH = 1024


class Token:
    """The token of one ``kind`` computed from the modules that define it."""

    def __init__(self, kind: str, modules: Mapping[str, Any], check: bool = True) -> None:
        """``modules``: stage modules by stage name; ``check=False`` skips the check that every
        module the kind needs is there (the latent stage encodes columns with
        :meth:`from_guidance` alone)."""
        self.spec = get_token(kind)
        for name in self.spec.modules if check else ():
            if modules.get(name) is None:
                raise ModelError(f"a {kind!r} token needs the {name!r} module")
        self.kind = kind
        self.value = modules.get("value")
        self.guidance = modules.get("guidance")
        self.latent = modules.get("latent")

    @property
    def context_length(self) -> int:
        """How many steps of history (ending at the token's step) the token reads."""
        if self.spec.reads_guidance:
            return int(self.guidance.hparams.context_length)
        if self.kind == "value" and getattr(self.value, "reads_previous", False):
            return 2  # the critic reads s_{t-1} too (ValueStage previous_observation)
        return 1

    @property
    def window_columns(self) -> tuple[str, ...]:
        """Columns beyond observations/timesteps/mask that the window must carry."""
        return ("returns_to_go",) if self.kind == "rtg" else ()

    @torch.no_grad()
    def __call__(self, window: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """The token of the step at each window's last position: (B,) for rtg / value,
        (B, d) for guidance / latent, None for ``none``. Windows are left-padded, so the last
        position is the step (see :mod:`d2t2.data.windows`)."""
        if self.kind == "none":
            return None
        if self.kind == "rtg":
            return window["returns_to_go"][:, -1].float()
        if self.kind == "value":
            return self.value.value(
                window["observations"][:, -1],
                window["timesteps"][:, -1],
                previous_of_last(window),
            )
        return self.from_guidance(self.guidance.predict_guidance(window))

    @torch.no_grad()
    def from_guidance(self, guidance: torch.Tensor) -> torch.Tensor:
        """G_t (B, obs_dim) raw -> the token: itself, or its VAE posterior mean (eq. 7)."""
        if self.kind == "latent":
            return self.latent.encode(guidance)
        return guidance


def previous_of_last(window: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
    """s_{t-1} of each window's last step, s_t where that step is its episode's first (the
    ``previous`` of a value stage with ``previous_observation``, as
    ``Trajectories.previous_observations``); None for one-step windows, which do not hold it."""
    obs, mask = window["observations"], window["mask"]
    if obs.shape[1] < 2:
        return None
    return torch.where(mask[:, -2, None], obs[:, -2], obs[:, -1])


def window_tensors(batch: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in batch.items()}


@torch.no_grad()
def in_batches(fn, n: int, batch: int = TOKEN_BATCH) -> np.ndarray:
    """``fn(rows)`` (a tensor per slice of ``range(n)``) over ``n`` rows, ``batch`` at a time,
    concatenated as one array: labels over a whole dataset without one giant forward pass."""
    parts = [fn(slice(i, min(n, i + batch))).numpy() for i in range(0, n, batch)]
    return np.concatenate(parts) if parts else np.zeros((0,), np.float32)


def step_tokens(token: Token, store, rows: np.ndarray, batch: int = TOKEN_BATCH) -> np.ndarray:
    """The token at each of the global steps ``rows`` of ``store`` (a
    :class:`~d2t2.data.Trajectories`), each from the window that ends at that step."""
    rows = np.asarray(rows, dtype=np.int64)
    out = []
    for start in range(0, rows.shape[0], batch):
        windows = gather_windows(
            store, rows[start : start + batch], token.context_length, token.window_columns
        )
        out.append(token(window_tensors(windows)).numpy())
    return np.concatenate(out) if out else np.zeros((0,), np.float32)


__all__ = ["TOKEN_BATCH", "Token", "in_batches", "step_tokens", "window_tensors"]
