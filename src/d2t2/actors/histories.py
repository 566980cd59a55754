"""Actions for a batch of *histories*: each an episode in progress, from its first step up to
now (step t), as a served model receives them (:mod:`d2t2.serving.predict` parses the input).

=================  ==========================================  ==================================
field              shape                                       meaning
=================  ==========================================  ==================================
``observations``   (t+1, obs_dim) floats                       s_0 .. s_t, flattened as in the
                                                               dataset
``actions``        (t,) ints or (t, act_dim) floats             a_0 .. a_{t-1}: the actions taken
``rewards``        (t,) floats                                  r_0 .. r_{t-1}: the rewards
=================  ==========================================  ==================================

Each actor class answers for histories with :meth:`d2t2.actors.Actor.history_actions`: the
DT family recomputes its window (Decision Transformer's exact evaluation semantics) with every
step's token computed as at evaluation time (:func:`policy_inputs`); IQL reads s_t and
s_{t-1}; ours replays each history through its actor. Histories must start at the episode's
first step: timesteps count from it and DT's return-to-go needs every reward so far.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from d2t2.bundle import Bundle, Spaces, bundle_spaces
from d2t2.conditioning import Token, step_tokens
from d2t2.data.trajectories import Trajectories
from d2t2.data.windows import gather_windows, window_rows
from d2t2.methods import get_method


@dataclass
class History:
    observations: np.ndarray  # (T, obs_dim) float32, T = t + 1
    actions: np.ndarray  # (T - 1,) int64 or (T - 1, act_dim) float32
    rewards: np.ndarray  # (T - 1,) float32


def history_store(histories: Sequence[History], spaces: Spaces, rtg_target: Any):
    """The histories as one flat :class:`~d2t2.data.Trajectories` (one episode each, one step
    per observation), so windows and tokens come from the same code as in training. The action
    of each history's last step is not known yet and stays 0 (the causal model never reads it
    to predict that action). With ``rtg_target`` the ``returns_to_go`` column holds the
    evaluation-time return-to-go: the target minus the rewards received before each step."""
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


def policy_inputs(
    bundle: Bundle, histories: Sequence[History], rtg_target: float | None = None
) -> dict[str, np.ndarray]:
    """The policy's window batch for the last step of each history, its conditioning column
    filled with the token of every real position (DT's target: ``rtg_target``, by default the
    dataset's best return)."""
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


__all__ = ["History", "history_store", "policy_inputs"]
