"""The task record: everything d2t2 knows about a task, in one table.

A task is found from an env id by a substring of the lower-cased id (:func:`task_of`; the
first record that matches wins). Evaluation, data preparation and ``d2t2 data info`` read
only this record, so they name no task themselves.

| task | env ids (substring) | outcome per episode (rewards and termination only) | rate reported | exact optimum | plots (besides ``returns.png``) |
|---|---|---|---|---|---|
| ``frozenlake`` | ``frozenlake`` (ours and gymnasium's) | ``success``: terminated with a positive reward (goal); ``failure``: terminated otherwise (hole); ``timeout``: truncated | ``success_rate`` | ours: P* by finite-horizon value iteration on the env's map and p (facts: ``frozenlake_map``, its rows) | ours: ``frozenlake_visits.png``; with guidance: ``frozenlake_guidance.png`` |
| ``tailgate`` | ``tailgate`` | ``crash``: terminated (only a crash terminates); ``timeout``: the 40 steps ran out | ``crash_rate`` | - | ``tailgate_traces.png`` |
| ``maze`` | ``pointmaze``, ``antmaze`` | ``success``: some step's reward shows the goal was within 0.45 (sparse reward 1, or dense ``exp(-dist) >= exp(-0.45)``); else ``failure`` if terminated, ``timeout`` if not | ``success_rate`` | - | - |
| ``gambling`` | ``gambling`` | ``success``: positive episode return; else ``failure`` | ``success_rate`` | - | - |

The outcome rules read no ``infos``, so they work on any Minari dataset, downloaded ones too.

A new task needs: its env module under ``d2t2/envs/`` (registered in :mod:`d2t2.envs`), its
data recipe under ``d2t2/collect/``, one experiment YAML under ``conf/``, and one :class:`Task`
record in :data:`TASKS` below (outcome rule and rate; optimum, facts and plots if it has them).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from d2t2.envs import plots
from d2t2.envs.frozenlake import StochasticFrozenLakeEnv, optimal_success_probability

#: One episode's outcome from its per-step rewards and whether it ended in a termination.
OutcomeRule = Callable[[np.ndarray, bool], str]


@dataclass(frozen=True)
class Plot:
    """One task plot of an evaluation: written to ``filename`` (reported under ``key``) when
    ``applies(result)``."""

    key: str
    filename: str
    draw: Callable[[Any, Path], Path]
    applies: Callable[[Any], bool] = lambda result: True


def _no_optimum(env) -> float | None:
    return None


def _no_facts(env) -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class Task:
    """One row of the module table."""

    name: str
    #: substrings of the lower-cased env id that select this task
    matches: tuple[str, ...]
    #: per-episode outcome (``"success"``, ``"crash"``, ``"failure"``, ``"timeout"``)
    outcome: OutcomeRule
    #: the headline rate reported (``"success_rate"``, ``"crash_rate"``) and the outcome counted
    rate: str
    counted: str
    #: the exact optimal success probability of a made env (``gym.make``), None where unknown
    optimum: Callable[[Any], float | None] = _no_optimum
    #: facts about a made env that the plots need (JSON-able), ``{}`` if none
    facts: Callable[[Any], Mapping[str, Any]] = _no_facts
    plots: tuple[Plot, ...] = ()

    def matches_id(self, env_id: str) -> bool:
        name = env_id.lower()
        return any(key in name for key in self.matches)


# --- outcome rules -----------------------------------------------------------------------------

# gymnasium-robotics mazes: sparse reward is 1 within 0.45 of the goal, dense is exp(-distance).
_MAZE_GOAL_REWARD = float(np.exp(-0.45)) - 1e-6


def _lake_outcome(rewards: np.ndarray, terminated: bool) -> str:
    if not terminated:
        return "timeout"
    return "success" if float(rewards.sum()) > 0 else "failure"


def _tailgate_outcome(rewards: np.ndarray, terminated: bool) -> str:
    return "crash" if terminated else "timeout"


def _maze_outcome(rewards: np.ndarray, terminated: bool) -> str:
    if rewards.size and float(rewards.max()) >= _MAZE_GOAL_REWARD:
        return "success"
    return "failure" if terminated else "timeout"


def _gambling_outcome(rewards: np.ndarray, terminated: bool) -> str:
    return "success" if float(rewards.sum()) > 0 else "failure"


# --- FrozenLake's optimum and facts --------------------------------------------------------------


def _lake(env):
    """The d2t2 StochasticFrozenLake inside ``env``, or None (e.g. gymnasium's FrozenLake)."""
    inner = env.unwrapped
    return inner if isinstance(inner, StochasticFrozenLakeEnv) else None


def _lake_optimum(env) -> float | None:
    """P* of a d2t2 StochasticFrozenLake env within its time limit (100 steps if it has none)."""
    inner = _lake(env)
    if inner is None:
        return None
    horizon = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 100
    return optimal_success_probability(inner.desc_rows, inner.p, horizon)


def _lake_facts(env) -> dict[str, Any]:
    inner = _lake(env)
    return {} if inner is None else {"frozenlake_map": list(inner.desc_rows)}


def _has_map(result) -> bool:
    return bool(result.task.get("frozenlake_map"))


def _has_map_and_guidance(result) -> bool:
    return _has_map(result) and any(len(t["guidance"]) for t in result.traces)


# --- the table -----------------------------------------------------------------------------------

TASKS: tuple[Task, ...] = (
    Task(
        "frozenlake",
        ("frozenlake",),
        _lake_outcome,
        "success_rate",
        "success",
        optimum=_lake_optimum,
        facts=_lake_facts,
        plots=(
            Plot("plot_visits", "frozenlake_visits.png", plots.plot_frozenlake_visits, _has_map),
            Plot(
                "plot_guidance",
                "frozenlake_guidance.png",
                plots.plot_frozenlake_guidance,
                _has_map_and_guidance,
            ),
        ),
    ),
    Task(
        "tailgate",
        ("tailgate",),
        _tailgate_outcome,
        "crash_rate",
        "crash",
        plots=(
            Plot(
                "plot_tailgate",
                "tailgate_traces.png",
                plots.plot_tailgate,
                lambda result: bool(result.traces),
            ),
        ),
    ),
    Task("maze", ("pointmaze", "antmaze"), _maze_outcome, "success_rate", "success"),
    Task("gambling", ("gambling",), _gambling_outcome, "success_rate", "success"),
)


def task_of(env_id: str | None) -> Task | None:
    """The record of ``env_id`` (e.g. ``"d2t2/Tailgate-v0"``, ``"PointMaze_UMaze-v3"``), None for
    an unknown task."""
    if not env_id:
        return None
    return next((task for task in TASKS if task.matches_id(env_id)), None)


__all__ = ["TASKS", "Plot", "Task", "task_of"]
