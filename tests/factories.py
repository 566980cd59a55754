"""Tiny datasets built in tests: flat arrays, .npz files and local Minari datasets."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


def random_episode_arrays(
    lengths, obs_dim=3, act_dim=2, discrete=False, num_actions=4, seed=0, terminate_last=True
) -> dict[str, np.ndarray]:
    """Flat per-step arrays for episodes of the given lengths (the .npz format)."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    ends = np.cumsum(lengths) - 1
    terminations = np.zeros(n, dtype=bool)
    truncations = np.zeros(n, dtype=bool)
    for i, end in enumerate(ends):
        if terminate_last and i % 2 == 0:
            terminations[end] = True
        else:
            truncations[end] = True
    if discrete:
        actions = rng.integers(0, num_actions, size=n)
    else:
        actions = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": actions,
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminations": terminations,
        "truncations": truncations,
    }


def write_npz(path, **arrays) -> str:
    np.savez(path, **arrays)
    return str(path)


def make_minari_dataset(dataset_id, lengths, dict_obs=False, discrete=False, seed=0):
    """A local Minari dataset (T+1 observations per episode), written with create_dataset_from_buffers."""
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    if dict_obs:
        obs_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-10, 10, (4,), np.float32),
                "achieved_goal": gym.spaces.Box(-10, 10, (2,), np.float32),
                "desired_goal": gym.spaces.Box(-10, 10, (2,), np.float32),
            }
        )
    else:
        obs_space = gym.spaces.Box(-10, 10, (3,), np.float32)
    act_space = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-1, 1, (2,), np.float32)
    buffers = []
    for i, length in enumerate(lengths):
        if dict_obs:
            obs = {
                k: rng.normal(size=(length + 1, *s.shape)).astype(np.float32)
                for k, s in obs_space.spaces.items()
            }
        else:
            obs = rng.normal(size=(length + 1, 3)).astype(np.float32)
        actions = (
            rng.integers(0, 3, size=length)
            if discrete
            else rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        )
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=actions,
                rewards=list(rng.normal(size=length)),
                terminations=[False] * (length - 1) + [i % 2 == 0],
                truncations=[False] * (length - 1) + [i % 2 == 1],
            )
        )
    return minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        observation_space=obs_space,
        action_space=act_space,
        algorithm_name="random",
        author="d2t2 tests",
        author_email="tests@d2t2.invalid",
        code_permalink="https://example.invalid/d2t2",
        description="test data",
        data_format="hdf5",
    )
