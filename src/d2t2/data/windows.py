"""Context windows of length K over episodes, gathered for a whole batch at once.

Padding is on the **left**: the window that ends at step t puts s_t at position K-1 and the
earlier steps of the same episode before it; when t is fewer than K-1 steps into its episode the
leftmost positions are padding (zeros, ``mask`` False, timestep 0). Every step of the data is
therefore the last position of exactly one window, which is where the sequence stages read their
prediction (and the position the evaluation engine queries).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from d2t2.data.trajectories import Trajectories

SAMPLING_MODES = ("steps", "episodes")


def window_rows(
    trajectories: Trajectories, ends: np.ndarray, context_length: int
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (B, K) of the windows ending at ``ends`` and their mask (B, K).

    Padded positions point at the window's own first real row (a valid index, then zeroed),
    so every gather below is one fancy-index with no bounds checks in Python.
    """
    ends = np.asarray(ends, dtype=np.int64)
    offsets = np.arange(1 - context_length, 1, dtype=np.int64)  # (K,) = -(K-1) .. 0
    rows = ends[:, None] + offsets[None, :]  # (B, K)
    starts = trajectories.episode_starts[trajectories.episode_index[ends]]  # (B,)
    mask = rows >= starts[:, None]
    np.maximum(rows, starts[:, None], out=rows)
    return rows, mask


def step_column(trajectories: Trajectories, name: str) -> np.ndarray:
    """A per-step column by name: a label column, else the derived ``rewards`` /
    ``returns_to_go`` (a label of the same name wins: serving puts the evaluation-time
    return-to-go there)."""
    if name in trajectories.labels:
        return trajectories.labels[name]
    if name == "rewards":
        return trajectories.rewards
    if name == "returns_to_go":
        return trajectories.returns_to_go()
    raise KeyError(f"no per-step column {name!r} (labels: {sorted(trajectories.labels)})")


def _extra_columns(trajectories: Trajectories, columns: tuple[str, ...] | None) -> tuple[str, ...]:
    if columns is None:
        return ("rewards", "returns_to_go", *trajectories.labels)
    return tuple(columns)


def gather_windows(
    trajectories: Trajectories,
    ends: np.ndarray,
    context_length: int,
    columns: tuple[str, ...] | None = None,
) -> dict[str, np.ndarray]:
    """The batch of windows ending at the global step indices ``ends`` (see module docstring).

    Returns ``observations`` (B, K, obs_dim), ``actions`` (B, K[, act_dim]), ``timesteps``
    (B, K) int64, ``mask`` (B, K) bool, and each of ``columns`` (label columns, ``rewards``,
    ``returns_to_go``; all of them by default) as (B, K[, d]).
    """
    rows, mask = window_rows(trajectories, ends, context_length)
    sources: dict[str, np.ndarray] = {
        "observations": trajectories.observations,
        "actions": trajectories.actions,
        "timesteps": trajectories.timesteps,
    }
    for name in _extra_columns(trajectories, columns):
        sources[name] = step_column(trajectories, name)
    batch = {name: _masked_take(column, rows, mask) for name, column in sources.items()}
    batch["mask"] = mask
    return batch


def gather_transitions(
    trajectories: Trajectories, steps: np.ndarray, columns: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """(s, a, r, s', terminal, t, truncation, s_{t-1}) rows for the value stage, plus
    ``columns`` (label columns, all by default); ``terminals`` excludes truncations."""
    steps = np.asarray(steps, dtype=np.int64)
    batch = {
        "observations": trajectories.observations[steps],
        "actions": trajectories.actions[steps],
        "rewards": trajectories.rewards[steps],
        "next_observations": trajectories.next_observations[steps],
        "terminals": trajectories.terminations[steps].astype(np.float32),
        # a time-aware critic reads t and ends its horizon at a time-limit truncation
        "timesteps": trajectories.timesteps[steps],
        "truncations": trajectories.truncations[steps].astype(np.float32),
        # a critic that reads the previous observation too (ValueStage previous_observation)
        "previous_observations": trajectories.previous_observations[steps],
    }
    names = trajectories.labels.keys() if columns is None else columns
    for name in names:
        if name not in batch:
            batch[name] = step_column(trajectories, name)[steps]
    return batch


def _masked_take(column: np.ndarray, rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = column[rows]  # (B, K, ...)
    out[~mask] = 0
    return out


class StepSampler:
    """Random batches of step indices, reproducible from (seed, epoch).

    ``sampling="steps"``: uniform over the candidate steps, i.e. an episode is chosen with
    probability proportional to its length (the official DT recipe). ``sampling="episodes"``:
    an episode uniformly, then a step uniformly inside it, so short episodes count as much as
    long ones.
    """

    def __init__(
        self,
        trajectories: Trajectories,
        candidate_steps: np.ndarray,
        batch_size: int,
        num_batches: int,
        seed: int = 0,
        sampling: str = "steps",
    ) -> None:
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"sampling must be one of {SAMPLING_MODES}, not {sampling!r}")
        self.candidates = np.asarray(candidate_steps, dtype=np.int64)
        self.batch_size = batch_size
        self.num_batches = num_batches
        self.seed = seed
        self.epoch = 0
        self._resume: int | None = None
        self._cumulative: np.ndarray | None = None
        if sampling == "episodes":
            episode = trajectories.episode_index[self.candidates]
            steps_per_episode = np.bincount(episode, minlength=trajectories.num_episodes)
            weights = 1.0 / steps_per_episode[episode]
            self._cumulative = np.cumsum(weights / weights.sum())

    def __len__(self) -> int:
        return self.num_batches

    def set_epoch(self, epoch: int) -> None:
        """Lightning calls this as every epoch starts, a resumed one too."""
        self.epoch = epoch

    def resume_at(self, batch: int) -> None:
        """Start the next iteration at overall batch ``batch`` (epoch ``batch //
        num_batches``, that many batches in): where an interrupted training stopped, so the
        batches after it are an uninterrupted run's."""
        self._resume = batch

    def __iter__(self) -> Iterator[np.ndarray]:
        skip = 0
        if self._resume is not None:
            self.epoch, skip = divmod(self._resume, self.num_batches)
            self._resume = None
        rng = np.random.default_rng((self.seed, self.epoch))
        self.epoch += 1
        for index in range(self.num_batches):
            if self._cumulative is None:
                picks = rng.integers(0, self.candidates.shape[0], size=self.batch_size)
            else:
                u = rng.random(self.batch_size)
                picks = np.minimum(
                    np.searchsorted(self._cumulative, u, side="right"), self.candidates.shape[0] - 1
                )
            if index >= skip:  # skipped batches are drawn and dropped: the stream stays the same
                yield self.candidates[picks]


class SequentialSteps:
    """Every candidate step once, in order, in batches (validation and labelling passes)."""

    def __init__(self, candidate_steps: np.ndarray, batch_size: int) -> None:
        self.candidates = np.asarray(candidate_steps, dtype=np.int64)
        self.batch_size = batch_size

    def __len__(self) -> int:
        return -(-self.candidates.shape[0] // self.batch_size)

    def __iter__(self) -> Iterator[np.ndarray]:
        for start in range(0, self.candidates.shape[0], self.batch_size):
            yield self.candidates[start : start + self.batch_size]
