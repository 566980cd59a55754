"""The served model's input: a batch of histories, parsed and checked against the bundle's
spaces; the actions come from the bundle's actor (:func:`d2t2.actors.predict_actions`).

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

How each method answers (:mod:`d2t2.actors.histories`): only the last ``context_length``
steps reach the transformers, recomputed from scratch each call (Decision Transformer's exact
evaluation semantics), and each step's conditioning token is computed as at evaluation time:
DT(m) uses the dataset's best return minus the rewards received before that step, VDT uses
V(s), D2T2-n uses g_zeta over the window of states ending at that step, D2T2 additionally
encodes that guidance with the VAE; ours replays the history through its steering actor.
Histories must start at the episode's first step: timesteps count from it and DT's
return-to-go needs every reward so far.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from d2t2.actors import History, predict_actions
from d2t2.bundle import Spaces, bundle_spaces
from d2t2.errors import ModelError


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


__all__ = [
    "History",
    "Spaces",
    "bundle_spaces",
    "parse_histories",
    "predict_actions",
]
