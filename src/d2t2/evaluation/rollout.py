"""Batched rollouts: one gymnasium vector env, one actor batched over its sub-environments.

Scheduling. ``episodes`` episodes are numbered 0..N-1 and episode ``i`` is reset with its own
seed :func:`episode_seed` ``(seed, i)``. A sub-environment that finishes an episode takes the
next unstarted one; once all N are started, finished sub-environments idle (they are still
stepped, because a vector env steps every sub-env, but their steps are not recorded). Since an
episode's randomness comes only from its own seed and the actors are deterministic, the records
do not depend on ``num_envs`` (up to float rounding of batched matrix products).

Autoreset. The vector env runs with ``AutoresetMode.DISABLED``: the engine resets exactly the
sub-envs that finished, with the seeds of their next episodes (``reset(seed=[...],
options={"reset_mask": done})``), so no transition of an old episode ever leaks into a new one,
and the actor's context rows of those sub-envs (its window history or KV cache, see
:mod:`d2t2.actors.modes`) are reset at the same moment.

Observations are flattened exactly as the data layer did for training
(:func:`d2t2.data.trajectories.flatten_observations`: Dict keys concatenated, Discrete
one-hot), then permuted into the bundle's ``obs_layout`` order if the env lists its keys in
another order. Continuous actions (tanh, in [-1, 1]) are rescaled to the env's Box bounds.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from d2t2.data.trajectories import flatten_observation_space, flatten_observations
from d2t2.errors import ConfigError, ModelError


def episode_seed(seed: int, index: int) -> int:
    """The reset seed of episode ``index`` of an evaluation with ``seed`` (independent streams
    per episode via NumPy's SeedSequence, so nearby seeds give unrelated episodes)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


# --- environments --------------------------------------------------------------------------


def make_vector_env(make: Callable[[], gym.Env], num_envs: int) -> SyncVectorEnv:
    return SyncVectorEnv([make] * num_envs, autoreset_mode=AutoresetMode.DISABLED)


class ObservationAdapter:
    """Batched env observations -> float32 (B, obs_dim) in the bundle's column layout."""

    def __init__(self, space: gym.Space, layout: dict[str, Any] | None, obs_dim: int) -> None:
        self.space = space
        env_layout, dim = flatten_observation_space(space)
        self.simple_box = isinstance(space, gym.spaces.Box)
        self.columns: np.ndarray | None = None
        wanted = {k: tuple(v) for k, v in (layout or env_layout).items()}
        if set(wanted) != set(env_layout) or any(
            wanted[k][1] - wanted[k][0] != env_layout[k][1] - env_layout[k][0] for k in wanted
        ):
            raise ModelError(
                f"the environment's observations {_describe(env_layout)} do not match the "
                f"bundle's {_describe(wanted)}"
            )
        if dim != obs_dim:
            raise ModelError(f"the environment gives {dim}-dim observations, the bundle {obs_dim}")
        if wanted != env_layout:
            # Same keys, another order: gather env columns into the bundle's order.
            columns = np.empty(dim, dtype=np.int64)
            for key, (start, stop) in wanted.items():
                env_start = env_layout[key][0]
                columns[start:stop] = np.arange(env_start, env_start + stop - start)
            self.columns = columns

    def __call__(self, obs: Any) -> np.ndarray:
        if self.simple_box:
            flat = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        else:
            flat = flatten_observations(self.space, obs)
        return flat if self.columns is None else flat[:, self.columns]


def _describe(layout: dict[str, Any]) -> str:
    return "{" + ", ".join(f"{k}: {v[1] - v[0]}" for k, v in layout.items()) + "}"


class ActionAdapter:
    """Policy actions (tensor) -> what the vector env's ``step`` takes."""

    def __init__(self, space: gym.Space, discrete: bool, action_dim: int) -> None:
        self.discrete = isinstance(space, gym.spaces.Discrete)
        if not self.discrete and not isinstance(space, gym.spaces.Box):
            raise ModelError(f"action space {space} is not supported (Discrete or Box)")
        size = int(space.n) if self.discrete else int(np.prod(space.shape))
        if (self.discrete, size) != (bool(discrete), int(action_dim)):
            kind = "discrete" if discrete else "continuous"
            raise ModelError(
                f"the environment's action space {space} does not fit the bundle's policy "
                f"({action_dim} {kind} actions)"
            )
        self.space = space
        self.low = self.scale = None
        if not self.discrete:
            low = np.asarray(space.low, dtype=np.float64)
            high = np.asarray(space.high, dtype=np.float64)
            finite = np.isfinite(low) & np.isfinite(high)
            # tanh outputs live in [-1, 1]; map them onto finite bounds (identity for [-1, 1]).
            self.low = np.where(finite, low, -1.0)
            self.scale = np.where(finite, (high - low) / 2.0, 1.0)

    def __call__(self, actions: torch.Tensor) -> np.ndarray:
        a = actions.detach().cpu().numpy()
        if self.discrete:
            return a.astype(np.int64).reshape(-1) + int(self.space.start)
        a = a.reshape(a.shape[0], *self.space.shape).astype(np.float64)
        return (self.low + (a + 1.0) * self.scale).astype(self.space.dtype)


# --- the loop ------------------------------------------------------------------------------


@contextlib.contextmanager
def one_thread():
    """Run the rollouts on one torch thread. A step's tensors are tiny (num_envs x a few
    tokens): intra-op threads only add synchronisation, and on a busy 2-core machine they made
    a policy step ~4x slower (7.8 ms -> 1.5 ms measured for a 3-layer, 64-dim policy)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class EpisodeRecord:
    index: int
    seed: int
    rewards: list[float] = field(default_factory=list)
    terminated: bool = False
    #: flat observations s_0..s_T (T+1 rows), the policy's actions a_0..a_{T-1} (before any
    #: rescaling to the env's bounds) and, for D2T2 methods, the guidance G_0..G_{T-1}
    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    guidance: list[np.ndarray] = field(default_factory=list)

    @property
    def length(self) -> int:
        return len(self.rewards)

    @property
    def total(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))


def run_episodes(
    envs: gym.vector.VectorEnv,
    actor,
    obs_adapter: ObservationAdapter,
    act_adapter: ActionAdapter,
    *,
    episodes: int,
    seed: int,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> list[EpisodeRecord]:
    """Run exactly ``episodes`` episodes on ``envs`` (all of whose sub-envs are used); returns
    their records in episode order."""
    n = envs.num_envs
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    seeds = [episode_seed(seed, i) for i in range(max(episodes, n))]
    # Slots beyond the quota run a throw-away episode (seeded, never recorded).
    current: list[EpisodeRecord | None] = [
        EpisodeRecord(i, seeds[i]) if i < episodes else None for i in range(n)
    ]
    next_index = min(n, episodes)
    finished: list[EpisodeRecord] = []
    obs, _ = envs.reset(seed=seeds[:n])
    flat = obs_adapter(obs)
    timesteps = np.zeros(n, dtype=np.int64)
    actor.begin(np.ones(n, dtype=bool))
    with torch.inference_mode(), one_thread():
        while len(finished) < episodes:
            x = torch.from_numpy(flat)
            t = torch.from_numpy(timesteps)
            actions = actor.act(x, t)
            taken = actions.numpy()
            guidance = None if actor.guidance is None else actor.guidance.numpy()
            obs, rewards, terminated, truncated, _ = envs.step(act_adapter(actions))
            actor.record(actions, t, rewards)
            new_flat = obs_adapter(obs)
            for i, rec in enumerate(current):
                if rec is None:
                    continue
                rec.observations.append(flat[i])
                rec.actions.append(taken[i])
                if guidance is not None:
                    rec.guidance.append(guidance[i])
                rec.rewards.append(float(rewards[i]))
            done = np.asarray(terminated) | np.asarray(truncated)
            timesteps += 1
            if done.any():
                reset_seeds: list[int | None] = [None] * n
                for i in np.flatnonzero(done):
                    rec = current[i]
                    if rec is not None:
                        rec.observations.append(new_flat[i])
                        rec.terminated = bool(terminated[i])
                        finished.append(rec)
                        if on_episode is not None:
                            on_episode(rec)
                    if next_index < episodes:
                        current[i] = EpisodeRecord(next_index, seeds[next_index])
                        next_index += 1
                    else:
                        current[i] = None
                    reset_seeds[i] = seeds[i] if current[i] is None else current[i].seed
                obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": done})
                new_flat = obs_adapter(obs)
                timesteps[done] = 0
                actor.begin(done)
            flat = new_flat
    return sorted(finished, key=lambda r: r.index)


__all__ = [
    "ActionAdapter",
    "EpisodeRecord",
    "ObservationAdapter",
    "episode_seed",
    "make_vector_env",
    "run_episodes",
]
