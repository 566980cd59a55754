"""Recipe ``pointmaze``: a noisy waypoint controller in gymnasium-robotics PointMaze (D4RL
maze2d / Minari pointmaze style).

Each episode is one ``PointMaze_<Maze>-v3`` episode with its own random goal and start (the
environment's defaults: sparse reward 1 within 0.45 of the goal, a continuing task truncated at
the registered time limit: 300 / 600 / 800 steps for umaze / medium / large). The controller
plans on the maze grid (breadth-first distances to the goal cell), steers to the centre of the
next cell on a shortest path (to the goal itself in the goal cell) with
``action = kp * (waypoint - position) - kd * velocity`` and adds N(0, noise^2) per component,
clipped to [-1, 1] (the D4RL maze2d gains kp 10, kd 1 and noise 0.5; ``noise`` is the standard
deviation).
The trajectories are many partial routes through the same maze: the stitching setting.

References (Monte Carlo, ``ref_episodes`` episodes, seeded): ``ref_min_score`` = uniform random
actions, ``ref_max_score`` = the same controller without noise.
Needs the optional ``tasks`` extra (gymnasium-robotics, MuJoCo).
"""

from __future__ import annotations

import importlib.util
import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from d2t2.collect.common import (
    Collected,
    Recipe,
    default_dataset_id,
    describe_stats,
    episode_stats,
    mean_return,
    rollout,
)
from d2t2.envs.make import make_env
from d2t2.errors import ConfigError

MAZES = {"umaze": "UMaze", "medium": "Medium", "large": "Large"}
DEFAULT_STEPS = 100_000  # default dataset size, in steps


@dataclass(frozen=True)
class PointMazeParams:
    maze: Literal["umaze", "medium", "large"] = "umaze"
    noise: float = 0.5
    """standard deviation of the Gaussian action noise"""
    kp: float = 10.0
    kd: float = 1.0
    ref_episodes: int = 20
    """episodes per Monte Carlo reference estimate"""

    def problems(self) -> dict[str, str]:
        out = {}
        if self.noise < 0:
            out["noise"] = "must be >= 0"
        if self.ref_episodes < 1:
            out["ref_episodes"] = "must be >= 1"
        return out

    @property
    def env_id(self) -> str:
        return f"PointMaze_{MAZES[self.maze]}-v3"


def check_available() -> None:
    if importlib.util.find_spec("gymnasium_robotics") is None:
        raise ConfigError(
            "recipe 'pointmaze' needs gymnasium-robotics and MuJoCo: pip install 'd2t2[tasks]'"
        )


class WaypointController:
    """Shortest-path waypoints on the maze grid plus a PD law toward them.

    ``plan`` must be called after each reset (the goal changes); distances are recomputed only
    when the goal cell changes.
    """

    def __init__(self, env, kp: float, kd: float, noise: float, rng: np.random.Generator):
        self.maze = env.unwrapped.maze
        self.free = np.array(self.maze.maze_map) != 1
        self.kp, self.kd, self.noise, self.rng = kp, kd, noise, rng
        self._goal_cell: tuple[int, int] | None = None
        self._dist = np.zeros_like(self.free, dtype=np.int64)

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        row, col = self.maze.cell_xy_to_rowcol(np.asarray(xy))
        return int(row), int(col)

    def _bfs(self, goal: tuple[int, int]) -> None:
        dist = np.full(self.free.shape, -1, dtype=np.int64)
        dist[goal] = 0
        queue = deque([goal])
        while queue:
            r, c = queue.popleft()
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                nr, nc = r + dr, c + dc
                if (
                    0 <= nr < dist.shape[0]
                    and 0 <= nc < dist.shape[1]
                    and self.free[nr, nc]
                    and dist[nr, nc] < 0
                ):
                    dist[nr, nc] = dist[r, c] + 1
                    queue.append((nr, nc))
        self._dist = dist
        self._goal_cell = goal

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        goal_cell = self._cell(goal)
        if goal_cell != self._goal_cell:
            self._bfs(goal_cell)
        cell = self._cell(position)
        if cell == goal_cell or self._dist[cell] <= 0:
            return np.asarray(goal, dtype=np.float64)
        best = None
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nb = (cell[0] + dr, cell[1] + dc)
            if self.free[nb] and 0 <= self._dist[nb] < self._dist[cell]:
                best = nb
                break
        if best is None:  # unreachable cell (should not happen): head for the goal
            return np.asarray(goal, dtype=np.float64)
        if best == goal_cell:
            return np.asarray(goal, dtype=np.float64)
        return np.asarray(self.maze.cell_rowcol_to_xy(np.array(best)), dtype=np.float64)

    def __call__(self, obs, _t=0) -> np.ndarray:
        state = obs["observation"]
        position, velocity = state[:2], state[2:4]
        target = self.waypoint(position, obs["desired_goal"])
        action = self.kp * (target - position) - self.kd * velocity
        if self.noise > 0:
            action = action + self.noise * self.rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def _collect(params: PointMazeParams, seed: int, episodes: int, advance) -> Collected:
    env = make_env(params.env_id)
    rng = np.random.default_rng(seed)
    controller = WaypointController(env, params.kp, params.kd, params.noise, rng)
    buffers = []
    for e in range(episodes):
        buffer, _ = rollout(env, controller, seed=seed if e == 0 else None)
        buffers.append(buffer)
        advance()

    ref_env = make_env(params.env_id)
    ref_rng = np.random.default_rng(seed + 1)
    expert = WaypointController(ref_env, params.kp, params.kd, 0.0, ref_rng)

    def random_policy(_obs, _t):
        return ref_rng.uniform(-1.0, 1.0, size=2).astype(np.float32)

    ref_min = mean_return(ref_env, lambda e: random_policy, params.ref_episodes, seed + 1)
    ref_max = mean_return(ref_env, lambda e: expert, params.ref_episodes, seed + 2)
    ref_env.close()
    stats = episode_stats(params.env_id, buffers)
    horizon = env.spec.max_episode_steps
    description = (
        f"gymnasium-robotics {params.env_id} (sparse reward, new random goal and start each "
        f"episode, {horizon} steps per episode). Behaviour: grid shortest-path waypoints with "
        f"action = {params.kp:g} * (waypoint - position) - {params.kd:g} * velocity + "
        f"N(0, {params.noise:g}^2), clipped to [-1, 1]; seed {seed}. References over "
        f"{params.ref_episodes} episodes: uniform random actions {ref_min:.4g} (ref_min_score), "
        f"noiseless controller {ref_max:.4g} (ref_max_score). Success = the goal was reached "
        f"(within 0.45) at least once. " + describe_stats(stats)
    )
    return Collected(
        episodes=buffers,
        env=env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name=f"waypoint controller (kp {params.kp:g}, kd {params.kd:g}) + N(0, {params.noise:g}^2)",
        description=description,
        requirements=["gymnasium-robotics>=1.3", "mujoco>=3.1"],
        extra={"stats": stats},
    )


def _default_episodes(params: PointMazeParams) -> int:
    horizon = {"umaze": 300, "medium": 600, "large": 800}[params.maze]
    return math.ceil(DEFAULT_STEPS / horizon)


RECIPE = Recipe(
    name="pointmaze",
    summary="noisy waypoint controller in gymnasium-robotics PointMaze (D4RL maze2d recipe)",
    params=PointMazeParams,
    default_episodes=_default_episodes,
    default_id=lambda params: default_dataset_id(
        f"pointmaze-{params.maze}", params, in_stem=("maze",)
    ),
    collect=_collect,
    check_available=check_available,
    smoke_params={"ref_episodes": 2},
)
