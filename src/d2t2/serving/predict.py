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

Every problem with the input is one line naming the history and the key (:class:`ModelError`;
the pyfunc turns it into MLflow's error for a bad request, HTTP 400 from ``mlflow models
serve``): a shape that does not fit the bundle, a value that is not a finite number, a discrete
action outside the action space, a key other than these three (it is refused, not ignored).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from d2t2.actors import History, predict_actions
from d2t2.bundle import Spaces, bundle_spaces
from d2t2.errors import ModelError

#: The keys of a history. Any other is refused rather than ignored: ``timesteps`` (a history
#: that does not start at the episode's first step) or ``returns_to_go`` would change nothing,
#: and the caller would never learn that its actions answer another question.
HISTORY_KEYS = ("observations", "actions", "rewards")


def parse_histories(model_input: Any, spaces: Spaces) -> list[History]:
    """A pandas DataFrame (one row per history), a list of dicts, or one dict (one history);
    every problem is a :class:`ModelError` of one line naming the history and the key."""
    return [_history(row, i, spaces) for i, row in enumerate(_rows(model_input))]


def _rows(model_input: Any) -> list[Mapping[str, Any]]:
    if isinstance(model_input, Mapping):
        return [model_input]
    if hasattr(model_input, "to_dict"):
        return model_input.to_dict("records")
    try:
        # a number or a string is no batch (over REST it arrives as a 0-d array)
        rows = None if isinstance(model_input, str | bytes) else list(model_input)
    except TypeError:
        rows = None
    if rows is None:
        raise ModelError(
            f"the input must be histories (a DataFrame, a list of dicts or one dict), "
            f"got {type(model_input).__name__}"
        )
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ModelError(
                f"history {i}: must be a mapping of {', '.join(HISTORY_KEYS)}, "
                f"got {type(row).__name__}"
            )
    return rows


def _history(row: Mapping[str, Any], i: int, spaces: Spaces) -> History:
    unknown = sorted(str(k) for k in row if k not in HISTORY_KEYS)
    if unknown:
        raise ModelError(
            f"history {i}: unknown key {', '.join(unknown)}; a history has "
            f"{', '.join(HISTORY_KEYS)} only, from the episode's first step"
        )
    if _missing(row.get("observations")):
        raise ModelError(f"history {i}: no observations (s_0 .. s_t, t >= 0)")
    obs = _numbers(row["observations"], np.float32, "observations", i)
    if obs.ndim != 2 or obs.shape[0] == 0 or obs.shape[1] != spaces.obs_dim:
        raise ModelError(
            f"history {i}: observations must be (t+1, {spaces.obs_dim}) with t >= 0, "
            f"got shape {obs.shape}"
        )
    t = obs.shape[0] - 1
    act_shape = (t,) if spaces.discrete_actions else (t, spaces.action_dim)
    actions = _optional(row.get("actions"), act_shape, np.float32, "actions", i)
    if spaces.discrete_actions:
        actions = _discrete(actions, spaces.action_dim, i)
    rewards = _optional(row.get("rewards"), (t,), np.float32, "rewards", i)
    return History(obs, actions, rewards)


def _stack(value: Any) -> Any:
    # MLflow's schema enforcement (versions registered with an input schema) turns nested lists
    # into object arrays of arrays.
    if isinstance(value, np.ndarray) and value.dtype == object:
        return [_stack(v) for v in value]
    return value


def _numbers(value: Any, dtype, name: str, i: int) -> np.ndarray:
    """``value`` as a finite array: a string, a ragged list or a NaN is the caller's mistake,
    not the policy's to act on (a NaN observation would give an action all the same)."""
    try:
        array = np.asarray(_stack(value), dtype=np.float64)
    except (ValueError, TypeError):
        raise ModelError(f"history {i}: {name} must be numbers, in lists of equal length") from None
    if not np.isfinite(array).all():
        raise ModelError(f"history {i}: {name} must be finite numbers, got NaN or infinity")
    return array.astype(dtype)


def _optional(value: Any, shape: tuple[int, ...], dtype, name: str, i: int) -> np.ndarray:
    """A missing or empty column is allowed only at t = 0, where there is nothing to give."""
    if _missing(value):
        value = []
    array = _numbers(value, dtype, name, i)
    if array.size == 0 and shape[0] == 0:
        return np.zeros(shape, dtype=dtype)
    if array.shape != shape:
        raise ModelError(
            f"history {i}: {name} must have shape {shape} (one per step before the last "
            f"observation), got {array.shape}"
        )
    return array


def _discrete(actions: np.ndarray, n: int, i: int) -> np.ndarray:
    """Discrete actions as int64, each a whole number in [0, n): a 2.5 is not truncated to 2,
    and a 7 never reaches the policy's embedding table."""
    bad = (actions != np.round(actions)) | (actions < 0) | (actions >= n)
    if bad.any():
        step = int(np.argmax(bad))
        raise ModelError(
            f"history {i}: actions must be integers in [0, {n}), got {actions[step]:g} at "
            f"step {step}"
        )
    return actions.astype(np.int64)


def _missing(value: Any) -> bool:
    """None, or the NaN pandas fills in for a key one record of a batch leaves out."""
    return value is None or (isinstance(value, float | np.floating) and bool(np.isnan(value)))


__all__ = [
    "History",
    "Spaces",
    "bundle_spaces",
    "parse_histories",
    "predict_actions",
]
