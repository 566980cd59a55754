"""Task-defined episode outcomes (success, crash, ...) computed from rewards and terminations only.

``d2t2 data info`` and evaluation report success and crash rates where the task defines them.
They must work on any Minari dataset, including downloaded ones that carry no ``infos``, so each
rule reads only an episode's rewards and whether it ended in a termination:

| task (matched in the env id, case-insensitive) | outcome |
|---|---|
| ``frozenlake`` (ours and gymnasium's) | ``success``: terminated with a positive reward (goal); ``failure``: terminated otherwise (hole); ``timeout``: truncated |
| ``tailgate`` | ``crash``: terminated (only a crash terminates); ``timeout``: the 40 steps ran out |
| ``pointmaze``, ``antmaze`` | ``success``: some step's reward shows the goal was within 0.45 (sparse reward 1, or dense ``exp(-dist) >= exp(-0.45)``); else ``failure`` if terminated, ``timeout`` if not |
| ``gambling`` | ``success``: positive episode return; else ``failure`` |

Rates: ``success_rate`` for success-type tasks, ``crash_rate`` for Tailgate; ``{}`` for an unknown
task or an empty list of episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

# gymnasium-robotics mazes: sparse reward is 1 within 0.45 of the goal, dense is exp(-distance).
_MAZE_GOAL_REWARD = float(np.exp(-0.45)) - 1e-6


def _frozenlake(rewards: np.ndarray, terminated: bool) -> str:
    if not terminated:
        return "timeout"
    return "success" if float(rewards.sum()) > 0 else "failure"


def _tailgate(rewards: np.ndarray, terminated: bool) -> str:
    return "crash" if terminated else "timeout"


def _maze(rewards: np.ndarray, terminated: bool) -> str:
    if rewards.size and float(rewards.max()) >= _MAZE_GOAL_REWARD:
        return "success"
    return "failure" if terminated else "timeout"


def _gambling(rewards: np.ndarray, terminated: bool) -> str:
    return "success" if float(rewards.sum()) > 0 else "failure"


#: substring of the lower-cased env id -> (per-episode rule, the rate reported, its outcome)
_RULES: dict[str, tuple[Callable[[np.ndarray, bool], str], str, str]] = {
    "frozenlake": (_frozenlake, "success_rate", "success"),
    "tailgate": (_tailgate, "crash_rate", "crash"),
    "pointmaze": (_maze, "success_rate", "success"),
    "antmaze": (_maze, "success_rate", "success"),
    "gambling": (_gambling, "success_rate", "success"),
}


def _rule(env_id: str | None):
    if not env_id:
        return None
    name = env_id.lower()
    for key, rule in _RULES.items():
        if key in name:
            return rule
    return None


def episode_outcome(env_id: str | None, rewards: np.ndarray, terminated: bool) -> str | None:
    """``"success"``, ``"crash"``, ``"failure"`` or ``"timeout"`` for one episode of ``env_id``
    (e.g. ``"d2t2/Tailgate-v0"``, ``"PointMaze_UMaze-v3"``), ``None`` for an unknown task."""
    rule = _rule(env_id)
    if rule is None:
        return None
    return rule[0](np.asarray(rewards, dtype=np.float64).reshape(-1), bool(terminated))


def outcome_rates(
    env_id: str | None,
    episode_rewards: Sequence[np.ndarray],
    episode_terminated: np.ndarray,
) -> dict[str, float]:
    """Task-defined rates over episodes: ``{"success_rate": x}`` or ``{"crash_rate": x}``.

    ``episode_rewards[e]`` holds episode e's per-step rewards and ``episode_terminated[e]``
    whether it ended in a termination (not a truncation). Unknown task or no episodes: ``{}``.
    """
    rule = _rule(env_id)
    terminated = np.asarray(episode_terminated, dtype=bool).reshape(-1)
    if len(episode_rewards) != terminated.size:
        raise ValueError(
            f"{len(episode_rewards)} reward arrays but {terminated.size} termination flags"
        )
    if rule is None or terminated.size == 0:
        return {}
    classify, rate_name, counted = rule
    hits = sum(
        classify(np.asarray(r, dtype=np.float64).reshape(-1), bool(t)) == counted
        for r, t in zip(episode_rewards, terminated, strict=True)
    )
    return {rate_name: hits / terminated.size}


__all__ = ["episode_outcome", "outcome_rates"]
