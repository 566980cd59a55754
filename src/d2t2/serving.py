"""Actions for a batch of histories from a policy bundle: what the registered pyfunc model serves.

Input: one *history* per episode in progress, from its first step up to now (step t):

=================  ==========================================  =====================================
key                shape                                       meaning
=================  ==========================================  =====================================
``observations``   (t+1, obs_dim) floats                       s_0 .. s_t, flattened as in the
                                                               dataset (Discrete one-hot, Dict keys
                                                               concatenated in the manifest's
                                                               ``obs_layout`` order)
``actions``        (t,) ints or (t, act_dim) floats             a_0 .. a_{t-1}: the actions taken
``rewards``        (t,) floats                                  r_0 .. r_{t-1}: the rewards received
=================  ==========================================  =====================================

Output: a_t for every history, ``(B,)`` int64 (discrete) or ``(B, act_dim)`` float32.

Only the last ``context_length`` steps reach the transformers, recomputed from scratch each call
(Decision Transformer's exact evaluation semantics), and each step's conditioning token is
computed as at evaluation time: DT(m) uses the dataset's best return minus the rewards received
before that step, VDT uses V(s), D2T2-n uses g_zeta over the window of states ending at that step,
D2T2 additionally encodes that guidance with the VAE. Histories must start at the episode's first
step: timesteps count from it and DT's return-to-go needs every reward so far.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from d2t2.bundle import Bundle
from d2t2.errors import ModelError


@dataclass
class History:
    observations: np.ndarray  # (T, obs_dim) float32, T = t + 1
    actions: np.ndarray  # (T - 1,) int64 or (T - 1, act_dim) float32
    rewards: np.ndarray  # (T - 1,) float32


@dataclass(frozen=True)
class Spaces:
    """What the predict input looks like for one bundle (also the MLflow signature's source)."""

    obs_dim: int
    action_dim: int
    discrete_actions: bool


def bundle_spaces(manifest: Mapping[str, Any]) -> Spaces:
    modules = manifest["modules"]
    hp = modules["policy" if "policy" in modules else "value"]["hparams"]
    return Spaces(int(hp["obs_dim"]), int(hp["action_dim"]), bool(hp["discrete_actions"]))


def parse_histories(model_input: Any, spaces: Spaces) -> list[History]:
    """A pandas DataFrame (one row per history), a list of dicts, or one dict (one history)."""
    if isinstance(model_input, Mapping):
        rows: Sequence[Mapping[str, Any]] = [model_input]
    elif hasattr(model_input, "to_dict"):
        rows = model_input.to_dict("records")
    else:
        rows = list(model_input)
    return [_history(row, i, spaces) for i, row in enumerate(rows)]


def _history(row: Mapping[str, Any], i: int, spaces: Spaces) -> History:
    obs = np.asarray(_stack(row.get("observations")), dtype=np.float32)
    if obs.ndim != 2 or obs.shape[0] == 0 or obs.shape[1] != spaces.obs_dim:
        raise ModelError(
            f"history {i}: observations must be (t+1, {spaces.obs_dim}) with t >= 0, "
            f"got shape {obs.shape}"
        )
    t = obs.shape[0] - 1
    act_shape = (t,) if spaces.discrete_actions else (t, spaces.action_dim)
    act_dtype = np.int64 if spaces.discrete_actions else np.float32
    actions = _optional(row.get("actions"), act_shape, act_dtype, "actions", i)
    rewards = _optional(row.get("rewards"), (t,), np.float32, "rewards", i)
    return History(obs, actions, rewards)


def _stack(value: Any) -> Any:
    # MLflow's schema enforcement turns nested lists into object arrays of arrays.
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [np.asarray(v) for v in value]
    return [] if value is None else value


def _optional(value: Any, shape: tuple[int, ...], dtype, name: str, i: int) -> np.ndarray:
    """A missing or empty column is allowed only at t = 0, where there is nothing to give."""
    if value is None or (np.ndim(value) == 0 and _is_nan(value)):
        value = []
    array = np.asarray(_stack(value), dtype=dtype)
    if array.size == 0 and shape[0] == 0:
        return np.zeros(shape, dtype=dtype)
    if array.shape != shape:
        raise ModelError(f"history {i}: {name} must have shape {shape}, got {array.shape}")
    return array


def _is_nan(value: Any) -> bool:
    try:
        return bool(np.isnan(value))
    except TypeError:
        return False


def predict_actions(bundle: Bundle, histories: Sequence[History]) -> np.ndarray:
    """a_t for each history (see the module docstring for the conditioning)."""
    import torch

    if not histories:
        raise ModelError("no histories to predict actions for")
    modules = bundle.modules
    if bundle.method == "iql":
        last = torch.from_numpy(np.stack([h.observations[-1] for h in histories]))
        return modules["value"].act(last).numpy()
    policy = modules["policy"]
    spaces = bundle_spaces(bundle.manifest)
    k = int(bundle.manifest["context_length"])
    ends = [h.observations.shape[0] - 1 for h in histories]
    batch = _windows(histories, ends, k, spaces)
    if policy.column is not None:
        batch[policy.column] = _conditioning(bundle, histories, ends, k, batch["mask"])
    with torch.no_grad():
        return policy.predict_action(_tensors(batch)).numpy()


def _tensors(batch: dict[str, np.ndarray]) -> dict[str, Any]:
    import torch

    return {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in batch.items()}


def _windows(
    histories: Sequence[History], ends: Sequence[int], k: int, spaces: Spaces
) -> dict[str, np.ndarray]:
    """Left-padded windows of ``k`` steps ending at step ``ends[i]`` of history ``i``, laid out
    as :func:`d2t2.data.windows.gather_windows` does; the action at the last position is not
    known yet and stays 0 (the causal model never reads it to predict that action)."""
    b = len(histories)
    observations = np.zeros((b, k, spaces.obs_dim), np.float32)
    if spaces.discrete_actions:
        actions = np.zeros((b, k), np.int64)
    else:
        actions = np.zeros((b, k, spaces.action_dim), np.float32)
    timesteps = np.zeros((b, k), np.int64)
    mask = np.zeros((b, k), bool)
    for i, (h, end) in enumerate(zip(histories, ends, strict=True)):
        start = max(0, end - k + 1)
        left = k - (end - start + 1)
        observations[i, left:] = h.observations[start : end + 1]
        actions[i, left : k - 1] = h.actions[start:end]
        timesteps[i, left:] = np.arange(start, end + 1)
        mask[i, left:] = True
    return {"observations": observations, "actions": actions, "timesteps": timesteps, "mask": mask}


def _conditioning(
    bundle: Bundle, histories: Sequence[History], ends: Sequence[int], k: int, mask: np.ndarray
) -> np.ndarray:
    """The raw conditioning column of every window position, zero on padding (as in training)."""
    import torch

    policy, modules = bundle.modules["policy"], bundle.modules
    b = len(histories)
    # (row, step) of every real window position, row-major: the order mask[mask] reads them.
    positions = [
        (i, p) for i, end in enumerate(ends) for p in range(end - int(mask[i].sum()) + 1, end + 1)
    ]
    if policy.conditioning == "rtg":
        # DT(m): the target is the best dataset return; rtg_p = target - rewards before step p.
        target = float(bundle.manifest["dataset"]["return_max"])
        so_far = [
            np.concatenate([[0.0], np.cumsum(h.rewards, dtype=np.float64)]) for h in histories
        ]
        values = np.array([target - so_far[i][p] for i, p in positions], np.float32)
    elif policy.conditioning == "value":
        states = np.stack([histories[i].observations[p] for i, p in positions])
        values = modules["value"].value(torch.from_numpy(states)).numpy()
    else:  # guidance, latent: g_zeta over the window of states ending at each position
        spaces = bundle_spaces(bundle.manifest)
        guidance_k = int(modules["guidance"].hparams.context_length)
        windows = _windows(
            [histories[i] for i, _ in positions], [p for _, p in positions], guidance_k, spaces
        )
        values = modules["guidance"].predict_guidance(_tensors(windows))
        if policy.conditioning == "latent":
            values = modules["latent"].encode(values)
        values = values.numpy()
    out = np.zeros((b, k, *values.shape[1:]), np.float32)
    out[mask] = values
    return out
