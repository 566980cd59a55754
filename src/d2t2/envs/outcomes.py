"""Task-defined episode outcomes (success, crash, ...) computed from rewards and terminations only.

``d2t2 data info``, data collection and evaluation report success and crash rates where the
task defines them. They must work on any Minari dataset, including downloaded ones that carry no
``infos``, so each rule reads only an episode's rewards and whether it ended in a termination.
The rules, and the rate each task reports (``success_rate``, or ``crash_rate`` for Tailgate), are
the task records' (:mod:`d2t2.envs.tasks`, whose table lists them); ``{}`` for an unknown task or
an empty list of episodes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from d2t2.envs.tasks import task_of


def episode_outcome(env_id: str | None, rewards: np.ndarray, terminated: bool) -> str | None:
    """``"success"``, ``"crash"``, ``"failure"`` or ``"timeout"`` for one episode of ``env_id``
    (e.g. ``"d2t2/Tailgate-v0"``, ``"PointMaze_UMaze-v3"``), ``None`` for an unknown task."""
    task = task_of(env_id)
    if task is None:
        return None
    return task.outcome(np.asarray(rewards, dtype=np.float64).reshape(-1), bool(terminated))


def outcome_rates(
    env_id: str | None,
    episode_rewards: Sequence[np.ndarray],
    episode_terminated: np.ndarray,
) -> dict[str, float]:
    """Task-defined rates over episodes: ``{"success_rate": x}`` or ``{"crash_rate": x}``.

    ``episode_rewards[e]`` holds episode e's per-step rewards and ``episode_terminated[e]``
    whether it ended in a termination (not a truncation). Unknown task or no episodes: ``{}``.
    """
    task = task_of(env_id)
    terminated = np.asarray(episode_terminated, dtype=bool).reshape(-1)
    if len(episode_rewards) != terminated.size:
        raise ValueError(
            f"{len(episode_rewards)} reward arrays but {terminated.size} termination flags"
        )
    if task is None or terminated.size == 0:
        return {}
    hits = sum(
        task.outcome(np.asarray(r, dtype=np.float64).reshape(-1), bool(t)) == task.counted
        for r, t in zip(episode_rewards, terminated, strict=True)
    )
    return {task.rate: hits / terminated.size}


__all__ = ["episode_outcome", "outcome_rates"]
