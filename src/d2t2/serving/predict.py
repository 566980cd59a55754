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

from d2t2.errors import ModelError
from d2t2.methods import get_method
from d2t2.serving.bundle import Bundle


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


def history_store(histories: Sequence[History], spaces: Spaces, rtg_target: Any):
    """The histories as one flat :class:`~d2t2.data.Trajectories` (one episode each, one step
    per observation), so windows and tokens come from the same code as in training. The action
    of each history's last step is not known yet and stays 0 (the causal model never reads it
    to predict that action). With ``rtg_target`` the ``returns_to_go`` column holds the
    evaluation-time return-to-go: the target minus the rewards received before each step."""
    import gymnasium as gym

    from d2t2.data.trajectories import Trajectories

    lengths = np.array([h.observations.shape[0] for h in histories], dtype=np.int64)
    starts = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    n = int(starts[-1])
    observations = np.concatenate([h.observations for h in histories]).astype(np.float32)
    act_shape = (n,) if spaces.discrete_actions else (n, spaces.action_dim)
    actions = np.zeros(act_shape, np.int64 if spaces.discrete_actions else np.float32)
    rewards = np.zeros(n, np.float32)
    for h, a in zip(histories, starts[:-1], strict=True):
        t = h.observations.shape[0] - 1
        actions[a : a + t] = h.actions
        rewards[a : a + t] = h.rewards
    labels = {}
    if rtg_target is not None:
        before = np.concatenate(
            [np.concatenate(([0.0], np.cumsum(h.rewards, dtype=np.float64))) for h in histories]
        )
        # a scalar target, or one per history
        targets = np.repeat(
            np.broadcast_to(np.asarray(rtg_target, np.float64), len(histories)), lengths
        )
        labels["returns_to_go"] = (targets - before).astype(np.float32)
    flags = np.zeros(n, bool)
    action_space = (
        gym.spaces.Discrete(spaces.action_dim)
        if spaces.discrete_actions
        else gym.spaces.Box(-1.0, 1.0, (spaces.action_dim,), np.float32)
    )
    return Trajectories(
        observations=observations,
        next_observations=observations,
        actions=actions,
        rewards=rewards,
        terminations=flags,
        truncations=flags,
        episode_starts=starts,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (spaces.obs_dim,), np.float32),
        action_space=action_space,
        labels=labels,
    )


def predict_actions(bundle: Bundle, histories: Sequence[History]) -> np.ndarray:
    """a_t for each history (see the module docstring for the conditioning)."""
    import torch

    from d2t2.conditioning import window_tensors

    if not histories:
        raise ModelError("no histories to predict actions for")
    actor = get_method(bundle.method).actor
    if actor == "iql":
        last = torch.from_numpy(np.stack([h.observations[-1] for h in histories]))
        # s_{t-1} (s_t on an episode's first step), for a value stage that reads it
        previous = torch.from_numpy(
            np.stack([h.observations[-min(2, len(h.observations))] for h in histories])
        )
        return bundle.modules["value"].act(last, previous).numpy()
    if actor == "steering":
        return _steering_actions(bundle, histories)
    batch = policy_inputs(bundle, histories)
    with torch.no_grad():
        return bundle.modules["policy"].predict_action(window_tensors(batch)).numpy()


def _steering_actions(bundle: Bundle, histories: Sequence[History]) -> np.ndarray:
    """Ours (d2t2-steer): each step's token is the code the steering actor *chose* at that step,
    which depends on the choices before it, so the actor replays each history from its first
    step (deterministic: the same choices as during the episode) and answers for the last."""
    import torch

    from d2t2.evaluation.policies import make_actor

    out = []
    for h in histories:
        actor = make_actor(bundle, 1)
        actor.begin(np.ones(1, dtype=bool))
        with torch.no_grad():
            for t in range(h.observations.shape[0]):
                step = torch.tensor([t])
                action = actor.act(torch.from_numpy(h.observations[t : t + 1]), step)
                if t < h.actions.shape[0]:
                    actor.record(torch.as_tensor(h.actions[t : t + 1]), step, h.rewards[t : t + 1])
        out.append(action.numpy()[0])
    return np.stack(out)


def policy_inputs(
    bundle: Bundle, histories: Sequence[History], rtg_target: float | None = None
) -> dict[str, np.ndarray]:
    """The policy's window batch for the last step of each history, its conditioning column
    filled with the token of every real position (DT's target: ``rtg_target``, by default the
    dataset's best return)."""
    from d2t2.conditioning import Token, step_tokens
    from d2t2.data.windows import gather_windows, window_rows

    method = get_method(bundle.method)
    modules = bundle.modules
    policy = modules["policy"]
    k = int(policy.hparams.context_length)
    token = Token(method.token, modules)
    target = None
    if method.token == "rtg":
        # DT(m): the best dataset return (as `d2t2 evaluate` without a target)
        target = rtg_target if rtg_target is not None else bundle.manifest["dataset"]["return_max"]
    store = history_store(histories, bundle_spaces(bundle.manifest), target)
    ends = store.episode_ends
    batch = gather_windows(store, ends, k, columns=())
    if method.token != "none":
        # The token of every real position of the policy's window, each from its own step.
        rows, mask = window_rows(store, ends, k)
        column = step_tokens(token, store, rows[mask])
        tokens = np.zeros((*mask.shape, *column.shape[1:]), np.float32)
        tokens[mask] = column
        batch[policy.column] = tokens
    return batch


__all__ = [
    "History",
    "Spaces",
    "bundle_spaces",
    "history_store",
    "parse_histories",
    "predict_actions",
]
