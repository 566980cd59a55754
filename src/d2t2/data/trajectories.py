"""One flat store of every step of every episode, and its validation.

Every stage reads this store; every loader (Minari, ``.npz``) builds it. Steps of all episodes
are concatenated; ``episode_starts`` (length E+1) delimits the episodes. Minari keeps T+1
observations per episode; here step t holds ``observations[t] = s_t`` and
``next_observations[t] = s_{t+1}``, so the final observation of each episode is the
``next_observations`` row of its last step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from d2t2.errors import DatasetError


@dataclass(frozen=True, eq=False)
class Trajectories:
    """Flat per-step arrays plus episode offsets; see docs/INTERFACES.md for the contract."""

    observations: np.ndarray  # (N, obs_dim) float32
    next_observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N,) int64 or (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32
    terminations: np.ndarray  # (N,) bool
    truncations: np.ndarray  # (N,) bool
    episode_starts: np.ndarray  # (E+1,) int64
    observation_space: gym.Space
    action_space: gym.Space
    obs_layout: dict[str, tuple[int, int]] = field(default_factory=dict)
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""
    env_id: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    ref_min_score: float | None = None
    ref_max_score: float | None = None

    # --- sizes -------------------------------------------------------------------------------

    @property
    def num_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_starts.shape[0] - 1)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def discrete_actions(self) -> bool:
        return isinstance(self.action_space, gym.spaces.Discrete)

    @property
    def action_dim(self) -> int:
        """Number of actions when discrete, else the action vector's length."""
        if isinstance(self.action_space, gym.spaces.Discrete):
            return int(self.action_space.n)
        return int(np.prod(self.action_space.shape))

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self.episode_starts)

    # --- per-step derived columns (computed once, cached on the frozen instance) ----------

    def _cached(self, name: str, compute):
        cache = self.__dict__.setdefault("_cache", {})
        if name not in cache:
            cache[name] = compute()
        return cache[name]

    @property
    def episode_index(self) -> np.ndarray:
        """(N,) int64: the episode each step belongs to."""
        return self._cached(
            "episode_index",
            lambda: np.repeat(np.arange(self.num_episodes, dtype=np.int64), self.episode_lengths),
        )

    @property
    def timesteps(self) -> np.ndarray:
        """(N,) int64: the step's index within its episode (0 at each episode's first step)."""
        return self._cached(
            "timesteps",
            lambda: (
                np.arange(self.num_steps, dtype=np.int64) - self.episode_starts[self.episode_index]
            ),
        )

    @property
    def episode_ends(self) -> np.ndarray:
        """(E,) int64: index of each episode's last step."""
        return self.episode_starts[1:] - 1

    @property
    def previous_observations(self) -> np.ndarray:
        """(N, obs_dim): s_{t-1} of every step, s_t itself at an episode's first step (what a
        critic that reads the previous observation sees there; the evaluation actors agree)."""

        def compute() -> np.ndarray:
            previous = np.empty_like(self.observations)
            previous[1:] = self.observations[:-1]
            first = self.episode_starts[:-1]
            previous[first] = self.observations[first]
            return previous

        return self._cached("previous_observations", compute)

    @property
    def final_observations(self) -> np.ndarray:
        """(E, obs_dim): s_T of each episode (Minari's extra observation)."""
        return self.next_observations[self.episode_ends]

    def episode_returns(self) -> np.ndarray:
        """(E,) float64: undiscounted return of each episode."""
        return self._cached(
            "episode_returns",
            lambda: np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts[:-1]),
        )

    def returns_to_go(self) -> np.ndarray:
        """(N,) float32: R_t = sum_{k=t}^{T} r_k within the episode (eq. 2)."""

        def compute() -> np.ndarray:
            csum = np.cumsum(self.rewards.astype(np.float64))
            total_at_end = csum[self.episode_ends][self.episode_index]
            before = np.concatenate(([0.0], csum[:-1]))
            return (total_at_end - before).astype(np.float32)

        return self._cached("returns_to_go", compute)

    def observation_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and std of the observations (std floored at 1e-6, constant -> 1)."""

        def compute() -> tuple[np.ndarray, np.ndarray]:
            obs = self.observations.astype(np.float64)
            mean = obs.mean(axis=0)
            std = obs.std(axis=0)
            std = np.where(std < 1e-6, 1.0, std)
            return mean.astype(np.float32), std.astype(np.float32)

        return self._cached("observation_stats", compute)

    # --- new stores ------------------------------------------------------------------------

    def with_labels(self, **columns: np.ndarray) -> Trajectories:
        """A store sharing these arrays with extra per-step label columns attached."""
        labels = dict(self.labels)
        for name, column in columns.items():
            column = np.asarray(column)
            if column.shape[0] != self.num_steps:
                raise DatasetError(
                    f"label column {name!r} has {column.shape[0]} rows; the dataset has "
                    f"{self.num_steps} steps"
                )
            if np.issubdtype(column.dtype, np.floating) and not np.isfinite(column).all():
                raise DatasetError(f"label column {name!r} contains NaN or inf")
            labels[name] = column
        return dataclasses.replace(self, labels=labels)

    def select_episodes(self, episodes: Sequence[int] | np.ndarray) -> Trajectories:
        """A new store holding only these episodes (in the given order), labels included."""
        episodes = np.asarray(episodes, dtype=np.int64)
        lengths = self.episode_lengths[episodes]
        rows = _ranges(self.episode_starts[episodes], lengths)
        starts = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
        return dataclasses.replace(
            self,
            observations=self.observations[rows],
            next_observations=self.next_observations[rows],
            actions=self.actions[rows],
            rewards=self.rewards[rows],
            terminations=self.terminations[rows],
            truncations=self.truncations[rows],
            episode_starts=starts,
            labels={k: v[rows] for k, v in self.labels.items()},
        )

    def steps_of(self, episodes: Sequence[int] | np.ndarray) -> np.ndarray:
        """Global step indices of these episodes, concatenated."""
        episodes = np.asarray(episodes, dtype=np.int64)
        return _ranges(self.episode_starts[episodes], self.episode_lengths[episodes])


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + n)`` for each (s, n), without a Python loop."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(lengths)[:-1])), lengths)
    return np.arange(total, dtype=np.int64) + offsets


# --- observation flattening ------------------------------------------------------------------


def flatten_observation_space(space: gym.Space) -> tuple[dict[str, tuple[int, int]], int]:
    """Column layout of a (possibly nested Dict) observation space: name -> (start, stop).

    Box leaves keep their flattened size; Discrete leaves become one-hot columns, so every
    stage can embed observations with one linear layer.
    """
    layout: dict[str, tuple[int, int]] = {}

    def visit(sub: gym.Space, prefix: str, start: int) -> int:
        if isinstance(sub, gym.spaces.Dict):
            for key, child in sub.spaces.items():
                start = visit(child, f"{prefix}{key}/", start)
            return start
        if isinstance(sub, gym.spaces.Box):
            size = int(np.prod(sub.shape))
        elif isinstance(sub, gym.spaces.Discrete):
            size = int(sub.n)
        else:
            raise DatasetError(
                f"observation space {sub} is not supported (use Box, Discrete or Dict of them)"
            )
        layout[prefix.rstrip("/") or "observation"] = (start, start + size)
        return start + size

    dim = visit(space, "", 0)
    return layout, dim


def flatten_observations(
    space: gym.Space, obs: Any, field_name: str = "observations", dtype: Any = np.float32
) -> np.ndarray:
    """Batch of observations (array or dict of arrays, leading axis = time) -> (T, obs_dim).

    ``dtype=None`` keeps each Box leaf's own dtype, so a loader can tell float64 values beyond
    float32's range from NaN or inf before it casts (:func:`build_trajectories`)."""
    parts: list[np.ndarray] = []

    def visit(sub: gym.Space, value: Any, name: str) -> None:
        if isinstance(sub, gym.spaces.Dict):
            if not isinstance(value, Mapping):
                raise DatasetError(f"{name} should be a dict with keys {list(sub.spaces)}")
            for key, child in sub.spaces.items():
                if key not in value:
                    raise DatasetError(f"{name} has no key {key!r}")
                visit(child, value[key], f"{name}/{key}")
            return
        arr = _numeric(np.asarray(value), name)
        if isinstance(sub, gym.spaces.Discrete):
            ids = arr.reshape(arr.shape[0]).astype(np.int64) - int(sub.start)
            if ids.size and (ids.min() < 0 or ids.max() >= sub.n):
                raise DatasetError(f"{name} has values outside Discrete({sub.n})")
            onehot = np.zeros((arr.shape[0], int(sub.n)), dtype=np.float32)
            onehot[np.arange(arr.shape[0]), ids] = 1.0
            parts.append(onehot)
        else:
            flat = arr.reshape(arr.shape[0], -1)
            parts.append(flat if dtype is None else flat.astype(dtype, copy=False))

    visit(space, obs, field_name)
    return np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]


def _numeric(arr: np.ndarray, name: str) -> np.ndarray:
    """``arr`` if it holds real numbers; ``name`` is ``"<where>: <field>"`` or a bare field."""
    if arr.dtype.kind not in "biuf":
        where, sep, field_name = name.rpartition(": ")
        prefix = f"{where}: " if sep else ""
        raise DatasetError(
            f"{prefix}field {field_name!r} has dtype {arr.dtype}; expected real numbers (string, "
            "object and complex arrays are refused)"
        )
    return arr


#: How many actions of a discrete space may never appear in the data. The policy has one output
#: per action, so ``num_actions=1e9`` would allocate a 1e9-row head (256 GB at width 64); a space
#: up to 1024 actions larger than the data's largest action is harmless and covers real cases
#: (an Atari game's 18 actions of which the data use 4).
MAX_UNSEEN_ACTIONS = 1024


def check_discrete_size(n: int, largest: int, what: str) -> None:
    """Refuse a discrete space of ``n`` values when the data's largest value is ``largest``
    (0-based) and more than :data:`MAX_UNSEEN_ACTIONS` values would never appear."""
    if n > largest + 1 + MAX_UNSEEN_ACTIONS:
        shown = n if n < 10**15 else f"{float(n):.3g}"
        raise DatasetError(
            f"{what} gives {shown} values but the data use only 0..{largest}: at most "
            f"{MAX_UNSEEN_ACTIONS} may be absent from the data (each one costs a network "
            "output); is the size wrong?"
        )


def _float32(arr: np.ndarray, name: str, where: str, n: int) -> np.ndarray:
    """``arr`` as float32, refused if any value is NaN or inf before or after the cast (float64
    values beyond float32's range turn into inf and make training diverge)."""
    with np.errstate(over="ignore", invalid="ignore"):
        cast = np.ascontiguousarray(arr, dtype=np.float32)
    bad = ~np.isfinite(cast.reshape(n, -1)).all(axis=1)
    if bad.any():
        step = int(np.flatnonzero(bad)[0])
        if np.isfinite(np.asarray(arr).reshape(n, -1)[step]).all():
            raise DatasetError(
                f"{where}: field {name!r} has values beyond float32's range (|x| > 3.4e38; "
                f"first at step {step}), which would become inf"
            )
        raise DatasetError(f"{where}: field {name!r} contains NaN or inf (first at step {step})")
    return cast


# --- building and validating -----------------------------------------------------------------


def build_trajectories(
    *,
    observations: np.ndarray,
    next_observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    terminations: np.ndarray,
    truncations: np.ndarray,
    episode_starts: np.ndarray,
    observation_space: gym.Space,
    action_space: gym.Space,
    obs_layout: dict[str, tuple[int, int]] | None = None,
    where: str = "dataset",
    **metadata: Any,
) -> Trajectories:
    """Validate flat arrays and return a store. ``where`` names the source in error messages.

    Per-step arrays have one row per step; ``rewards``, ``terminations`` and ``truncations``
    one value per step ((N,) or (N, 1)); observations at least one column, ``next_observations``
    as many as ``observations``; every float is finite as float32.
    """
    fields = {
        "observations": observations,
        "next_observations": next_observations,
        "actions": actions,
        "rewards": rewards,
        "terminations": terminations,
        "truncations": truncations,
    }
    n = _check_step_counts(fields, where)
    obs_width = _observation_width(observations, next_observations, where)
    observations = _float32(observations.reshape(n, obs_width), "observations", where, n)
    next_observations = _float32(
        next_observations.reshape(n, obs_width), "next_observations", where, n
    )
    rewards = _float32(rewards.reshape(n), "rewards", where, n)
    for name in ("terminations", "truncations"):
        arr = fields[name]
        if arr.dtype != np.bool_ and not np.isin(arr, (0, 1)).all():
            raise DatasetError(f"{where}: field {name!r} must hold only 0/1 (or booleans)")
    episode_starts = _episode_offsets(episode_starts, n, where)
    actions = _checked_actions(actions, action_space, n, where)

    if obs_layout is None:
        obs_layout, _ = flatten_observation_space(observation_space)
    return Trajectories(
        observations=observations,
        next_observations=next_observations,
        actions=np.ascontiguousarray(actions),
        rewards=rewards,
        terminations=np.asarray(terminations).reshape(n).astype(bool),
        truncations=np.asarray(truncations).reshape(n).astype(bool),
        episode_starts=episode_starts,
        observation_space=observation_space,
        action_space=action_space,
        obs_layout=obs_layout,
        **metadata,
    )


def _check_step_counts(fields: dict[str, np.ndarray], where: str) -> int:
    """The number of steps N, once every per-step field is numeric with N rows, and the
    one-value fields hold one value per step."""
    for name, arr in fields.items():
        _numeric(arr, f"{where}: {name}")
        if arr.ndim == 0:
            raise DatasetError(
                f"{where}: field {name!r} is a scalar; expected one row per step (N, ...)"
            )
    n = fields["rewards"].shape[0]
    if n == 0:
        raise DatasetError(f"{where}: the dataset has no steps")
    for name, arr in fields.items():
        if arr.shape[0] != n:
            raise DatasetError(
                f"{where}: field {name!r} has {arr.shape[0]} rows but 'rewards' has {n}; "
                "all per-step arrays must have the same length"
            )
    for name in ("rewards", "terminations", "truncations"):
        if fields[name].shape not in ((n,), (n, 1)):
            raise DatasetError(
                f"{where}: field {name!r} has shape {fields[name].shape}; expected ({n},), one "
                "value per step"
            )
    return n


def _observation_width(observations: np.ndarray, next_observations: np.ndarray, where: str) -> int:
    """Columns of a flattened observation: at least one, the same for s_t and s_{t+1}."""
    obs_width = int(np.prod(observations.shape[1:]))
    if obs_width == 0:
        raise DatasetError(
            f"{where}: field 'observations' has shape {observations.shape}: an observation needs "
            "at least one dimension"
        )
    next_width = int(np.prod(next_observations.shape[1:]))
    if next_width != obs_width:
        raise DatasetError(
            f"{where}: field 'next_observations' has {next_width} columns but 'observations' "
            f"has {obs_width}; they must have the same width"
        )
    return obs_width


def _episode_offsets(episode_starts: np.ndarray, n: int, where: str) -> np.ndarray:
    """``episode_starts`` as int64, refused unless its episodes are non-empty and tile 0..n."""
    episode_starts = np.asarray(episode_starts, dtype=np.int64)
    lengths = np.diff(episode_starts)
    if (lengths <= 0).any():
        bad = int(np.flatnonzero(lengths <= 0)[0])
        raise DatasetError(f"{where}: episode {bad} has length 0; every episode needs a step")
    if episode_starts[0] != 0 or episode_starts[-1] != n:
        raise DatasetError(f"{where}: episode offsets do not cover the {n} steps")
    return episode_starts


def _checked_actions(
    actions: np.ndarray, action_space: gym.Space, n: int, where: str
) -> np.ndarray:
    """The actions in the store's form, refused unless they fit ``action_space``."""
    if isinstance(action_space, gym.spaces.Discrete):
        return _discrete_actions(actions, action_space, n, where)
    if isinstance(action_space, gym.spaces.Box):
        return _box_actions(actions, action_space, n, where)
    raise DatasetError(f"{where}: action space {action_space} is not supported")


def _discrete_actions(
    actions: np.ndarray, action_space: gym.spaces.Discrete, n: int, where: str
) -> np.ndarray:
    """(n,) int64 action indices, 0-based whatever the space's ``start``."""
    acts = actions.reshape(n, -1)
    if acts.shape[1] != 1:
        raise DatasetError(f"{where}: discrete 'actions' must be one integer per step")
    if not np.isfinite(acts).all() or (acts != np.round(acts)).any():
        raise DatasetError(f"{where}: discrete 'actions' must be integers")
    actions = acts[:, 0].astype(np.int64) - int(action_space.start)
    if actions.min() < 0 or actions.max() >= action_space.n:
        raise DatasetError(
            f"{where}: field 'actions' has values outside the action space "
            f"Discrete({action_space.n})"
        )
    check_discrete_size(
        int(action_space.n), int(actions.max()), f"{where}: the action space {action_space}"
    )
    return actions


def _box_actions(
    actions: np.ndarray, action_space: gym.spaces.Box, n: int, where: str
) -> np.ndarray:
    """(n, width) float32 actions inside the space's bounds, give or take 1e-5 relative."""
    width = int(np.prod(action_space.shape))
    if width == 0 or int(np.prod(actions.shape[1:])) == 0:
        raise DatasetError(
            f"{where}: field 'actions' has shape {actions.shape} (action space "
            f"{action_space}): an action needs at least one dimension"
        )
    actions = actions.reshape(n, -1)
    if actions.shape[1] != width:
        raise DatasetError(
            f"{where}: 'actions' have {actions.shape[1]} columns; the action space "
            f"{action_space} has {width}"
        )
    actions = _float32(actions, "actions", where, n)
    low = np.broadcast_to(action_space.low.reshape(-1), actions.shape[1:])
    high = np.broadcast_to(action_space.high.reshape(-1), actions.shape[1:])
    tol = 1e-5 * np.maximum(1.0, np.abs(np.where(np.isfinite(high), high, 0)))
    if (actions < low - tol).any() or (actions > high + tol).any():
        raise DatasetError(
            f"{where}: field 'actions' has values outside the action space "
            f"[{action_space.low.min()}, {action_space.high.max()}]"
        )
    return actions
