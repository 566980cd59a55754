"""Tiny hand-built datasets for the stage tests (stores, data modules, window batches)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from d2t2.data import Trajectories, build_trajectories, gather_windows
from d2t2.data.datamodule import TrajectoryDataModule


def make_trajectories(
    *,
    observations: np.ndarray,
    next_observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    episode_starts: np.ndarray,
    n_actions: int | None,
    terminal_ends: bool = True,
    labels: dict[str, np.ndarray] | None = None,
) -> Trajectories:
    """A validated store; ``n_actions`` None = continuous actions in [-1, 1]."""
    n, obs_dim = observations.shape
    ends = np.zeros(n, dtype=bool)
    ends[np.asarray(episode_starts)[1:] - 1] = True
    action_space = (
        gym.spaces.Discrete(n_actions)
        if n_actions is not None
        else gym.spaces.Box(-1.0, 1.0, (actions.reshape(n, -1).shape[1],), np.float32)
    )
    store = build_trajectories(
        observations=observations.astype(np.float32),
        next_observations=next_observations.astype(np.float32),
        actions=actions,
        rewards=rewards.astype(np.float32),
        terminations=ends & terminal_ends,
        truncations=ends & (not terminal_ends),
        episode_starts=np.asarray(episode_starts, dtype=np.int64),
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        action_space=action_space,
    )
    return store.with_labels(**(labels or {}))


def random_trajectories(
    discrete: bool,
    obs_dim: int = 3,
    action_dim: int = 2,
    n_episodes: int = 4,
    length: int = 5,
    label_dims: dict[str, int] | None = None,
    seed: int = 0,
) -> Trajectories:
    """Random episodes of equal length; label columns of the given widths (0 = scalar)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    obs = rng.normal(2.0, 3.0, (n + n_episodes, obs_dim))  # offset/scale: stats matter
    keep = np.ones(n + n_episodes, dtype=bool)
    keep[np.arange(1, n_episodes + 1) * (length + 1) - 1] = False  # each episode's final obs
    observations = obs[keep]
    next_observations = obs[np.roll(keep, 1)]
    actions = (
        rng.integers(0, action_dim, n)
        if discrete
        else rng.uniform(-1, 1, (n, action_dim)).astype(np.float32)
    )
    labels = {
        name: rng.normal(size=(n,) if d == 0 else (n, d)).astype(np.float32)
        for name, d in (label_dims or {}).items()
    }
    return make_trajectories(
        observations=observations,
        next_observations=next_observations,
        actions=actions,
        rewards=rng.normal(size=n),
        episode_starts=np.arange(n_episodes + 1) * length,
        n_actions=action_dim if discrete else None,
        labels=labels,
    )


def datamodule(
    store: Trajectories, context_length: int = 3, batch_size: int = 8, batches: int = 1, **kw
) -> TrajectoryDataModule:
    return TrajectoryDataModule.from_trajectories(
        store,
        context_length=context_length,
        batch_size=batch_size,
        batches_per_epoch=batches,
        max_val_batches=1,
        **kw,
    )


def window_batch(store: Trajectories, context_length: int, steps=None) -> dict[str, torch.Tensor]:
    """Windows ending at ``steps`` (default: every step), as the data module serves them."""
    steps = np.arange(store.num_steps) if steps is None else np.asarray(steps)
    batch = gather_windows(store, steps, context_length)
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def transition_batch(store: Trajectories) -> dict[str, torch.Tensor]:
    from d2t2.data import gather_transitions

    batch = gather_transitions(store, np.arange(store.num_steps))
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
