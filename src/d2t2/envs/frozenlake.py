"""Stochastic FrozenLake (paper section 4 and appendix C.2) and its exact optimal solution.

The paper varies ``p``, the probability that the agent moves the way it intended; the remaining
``1 - p`` is split evenly over the two perpendicular moves (gymnasium's ``success_rate`` of a
slippery ``FrozenLake-v1``). Since the transition model is known, finite-horizon value iteration
gives the exact optimal success probability within the time limit: the reference for "% of
optimal" in evaluation, with no Monte Carlo error and no trained expert needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.toy_text.frozen_lake import MAPS, FrozenLakeEnv

DEFAULT_P = 0.6
DEFAULT_HORIZON = 100

MapSpec = str | Sequence[str]


def resolve_desc(map_name_or_desc: MapSpec) -> list[str]:
    """A map name (``"4x4"``, ``"8x8"``), rows joined by commas (``"SFF,FHF,FFG"``) or a list of
    rows -> the list of row strings.

    Custom maps must be rectangular, use only ``SFHG``, and contain exactly one ``S`` and at least
    one ``G`` (a map without a start or goal has no meaningful success rate).
    """
    if isinstance(map_name_or_desc, str):
        if map_name_or_desc in MAPS:
            rows = list(MAPS[map_name_or_desc])
        elif "," in map_name_or_desc or set(map_name_or_desc) <= set("SFHG"):
            rows = [r.strip() for r in map_name_or_desc.split(",")]
        else:
            raise ValueError(
                f"unknown map {map_name_or_desc!r}: use one of {sorted(MAPS)} or rows such as "
                "'SFFF,FHFH,FFFH,HFFG'"
            )
    else:
        rows = [str(r) for r in map_name_or_desc]
    if not rows or any(len(r) != len(rows[0]) for r in rows) or not rows[0]:
        raise ValueError(f"map rows must be non-empty and of equal length, got {rows}")
    letters = "".join(rows)
    if set(letters) - set("SFHG"):
        raise ValueError(f"map may only use the letters S, F, H, G, got {rows}")
    if letters.count("S") != 1 or "G" not in letters:
        raise ValueError(f"map needs exactly one S and at least one G, got {rows}")
    return rows


class StochasticFrozenLakeEnv(gym.Env):
    """Slippery FrozenLake with intended-move probability ``p``.

    Observations are one-hot ``Box(0, 1, (n_states,), float32)`` by default (what DoC and the
    paper feed to sequence models); ``one_hot=False`` gives gymnasium's ``Discrete(n_states)``.
    Reward 1 on reaching the goal, 0 otherwise; reaching a goal or hole terminates. The 100-step
    time limit comes from the registration (``d2t2/StochasticFrozenLake-v0``).
    ``info["outcome"]`` is ``"success"`` (goal) or ``"failure"`` (hole) when an episode
    terminates; a time-limit truncation is a ``"timeout"`` (see :mod:`d2t2.envs.outcomes`).

    Rendering: ``"ansi"`` is gymnasium's text map; ``"rgb_array"`` is drawn here with numpy
    (:func:`render_lake`), because gymnasium's own needs pygame, which d2t2 does not depend on.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        p: float = DEFAULT_P,
        map_name: str = "4x4",
        desc: Sequence[str] | None = None,
        one_hot: bool = True,
        render_mode: str | None = None,
    ) -> None:
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"p must lie in [0, 1], got {p}")
        self.p = float(p)
        self.desc_rows = resolve_desc(desc if desc is not None else map_name)
        self.one_hot = bool(one_hot)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            modes = ", ".join(map(repr, self.metadata["render_modes"]))
            raise ValueError(f"render_mode must be None, {modes}; got {render_mode!r}")
        self.render_mode = render_mode
        self._lake = FrozenLakeEnv(
            # Only the text map is delegated: the inner env's rgb_array would import pygame.
            render_mode="ansi" if render_mode == "ansi" else None,
            desc=self.desc_rows,
            is_slippery=True,
            success_rate=self.p,
        )
        self.n_states = int(self._lake.observation_space.n)
        self.action_space = spaces.Discrete(4)
        if self.one_hot:
            self.observation_space = spaces.Box(0.0, 1.0, (self.n_states,), dtype=np.float32)
        else:
            self.observation_space = spaces.Discrete(self.n_states)

    def _obs(self, state: int) -> Any:
        if not self.one_hot:
            return int(state)
        obs = np.zeros(self.n_states, dtype=np.float32)
        obs[int(state)] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # The inner env keeps its own RNG for the slips: seed it from ours so one seed fixes both.
        inner_seed = None if seed is None else int(self.np_random.integers(2**31))
        state, info = self._lake.reset(seed=inner_seed)
        return self._obs(state), dict(info)

    def step(self, action):
        state, reward, terminated, truncated, info = self._lake.step(int(action))
        info = dict(info)
        if terminated:
            info["outcome"] = "success" if reward > 0 else "failure"
        return self._obs(state), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode == "ansi":
            return self._lake.render()
        if self.render_mode == "rgb_array":
            return render_lake(self.desc_rows, self.state)
        gym.logger.warn(
            "render() called without a render_mode: make the env with render_mode='ansi' or "
            "'rgb_array'"
        )
        return None

    def close(self) -> None:
        self._lake.close()

    @property
    def state(self) -> int:
        """The current cell index (row * ncol + col)."""
        return int(self._lake.s)


#: (R, G, B) of each map letter, the agent and the cell borders in :func:`render_lake`.
LAKE_COLOURS = {
    "S": (170, 205, 235),
    "F": (205, 228, 246),
    "H": (25, 45, 80),
    "G": (240, 190, 40),
}
AGENT_COLOUR = (200, 40, 40)
BORDER_COLOUR = (140, 160, 180)


def render_lake(desc_rows: Sequence[str], state: int, cell: int = 32) -> np.ndarray:
    """The map as an RGB uint8 array of ``(rows * cell, cols * cell, 3)``: one flat colour per
    cell (:data:`LAKE_COLOURS`), thin borders, and the agent as a square in cell ``state``."""
    letters = np.array([list(row) for row in desc_rows])
    nrow, ncol = letters.shape
    cells = np.zeros((nrow, ncol, 3), dtype=np.uint8)
    for letter, colour in LAKE_COLOURS.items():
        cells[letters == letter] = colour
    frame = cells.repeat(cell, axis=0).repeat(cell, axis=1)
    frame[::cell] = BORDER_COLOUR
    frame[:, ::cell] = BORDER_COLOUR
    row, col = divmod(int(state), ncol)
    inset = cell // 4
    frame[
        row * cell + inset : (row + 1) * cell - inset, col * cell + inset : (col + 1) * cell - inset
    ] = AGENT_COLOUR
    return frame


# --- exact solution -------------------------------------------------------------------------


def transition_model(
    map_name_or_desc: MapSpec, p: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The true MDP of a (map, p): ``P`` (S, A, S'), ``R`` (S, A) expected immediate reward,
    ``terminal`` (S,) bool (goal and hole cells), ``start`` (S,) initial distribution.

    Built from gymnasium's own transition table, so it cannot drift from the simulator.
    """
    lake = FrozenLakeEnv(desc=resolve_desc(map_name_or_desc), is_slippery=True, success_rate=p)
    n_s, n_a = int(lake.observation_space.n), int(lake.action_space.n)
    trans = np.zeros((n_s, n_a, n_s))
    reward = np.zeros((n_s, n_a))
    for s in range(n_s):
        for a in range(n_a):
            for prob, s2, r, _done in lake.P[s][a]:
                trans[s, a, s2] += prob
                reward[s, a] += prob * r
    letters = np.asarray(lake.desc, dtype="U1").ravel()
    terminal = np.isin(letters, ["G", "H"])
    return trans, reward, terminal, lake.initial_state_distrib.copy()


def finite_horizon_value_iteration(
    trans: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    horizon: int,
    *,
    available: np.ndarray | None = None,
    action_weights: np.ndarray | None = None,
    expectile: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction over ``horizon`` steps, undiscounted (the time limit is the horizon).

    Returns ``values`` (horizon + 1, S), ``values[k]`` = optimal expected return with k steps
    left, and ``policy`` (horizon, S) int, ``policy[t]`` = optimal action at time step t (k =
    horizon - t steps left). Ties go to the lowest action index, so the policy is deterministic.
    Terminal states are absorbing with value 0.

    ``available`` (S, A) bool restricts both the max and the policy to those actions (a state
    with none has value 0). ``expectile`` tau replaces the max by IQL's in-sample value: the
    tau-expectile of Q(s, .) over the actions weighted by ``action_weights`` (S, A), the data's
    action frequencies (Kostrikov et al. 2022, eq. 5: V's expectile loss at its fixed point);
    tau = 0.5 is the weighted mean (the weights' policy evaluated), tau -> 1 the max. The policy
    is still the argmax of Q.
    """
    n_s, n_a = trans.shape[:2]
    if available is None:
        available = np.ones((n_s, n_a), dtype=bool)
    live = available.any(axis=1) & ~terminal
    values = np.zeros((horizon + 1, n_s))
    policy = np.zeros((horizon, n_s), dtype=np.int64)
    for k in range(1, horizon + 1):
        q = reward + trans @ values[k - 1]  # (S, A)
        q[terminal] = 0.0
        masked = np.where(available, q, -np.inf)
        if expectile is None:
            values[k] = np.where(live, masked.max(axis=1), 0.0)
        else:
            weights = np.where(available, action_weights, 0.0)
            values[k] = np.where(live, _weighted_expectile(q, weights, expectile), 0.0)
        policy[horizon - k] = masked.argmax(axis=1)
    return values, policy


def _weighted_expectile(q: np.ndarray, weights: np.ndarray, tau: float) -> np.ndarray:
    """Per row, the v solving tau E[(q - v)+] = (1 - tau) E[(v - q)+] under ``weights``: the
    minimiser of the expectile loss (bisection; the left side minus the right falls with v)."""
    lo, hi = q.min(axis=1), q.max(axis=1)
    for _ in range(60):
        v = (lo + hi) / 2
        above = (weights * np.maximum(q - v[:, None], 0.0)).sum(axis=1)
        below = (weights * np.maximum(v[:, None] - q, 0.0)).sum(axis=1)
        higher = tau * above > (1 - tau) * below
        lo, hi = np.where(higher, v, lo), np.where(higher, hi, v)
    return (lo + hi) / 2


def empirical_model(
    cells: np.ndarray,
    actions: np.ndarray,
    next_cells: np.ndarray,
    rewards: np.ndarray,
    n_s: int,
    n_a: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The MDP a dataset's transitions estimate (counts): ``P`` (S, A, S'), ``R`` (S, A) mean
    reward, ``seen`` (S, A) bool (the pairs the data has), ``frequencies`` (S, A) the data's
    action frequencies per cell. Unseen pairs have no transitions. Solved with
    :func:`finite_horizon_value_iteration` (``available=seen``) it is the best any learner that
    trusts only the data can do; with ``expectile`` it is IQL's fixed point on the data."""
    counts = np.zeros((n_s, n_a, n_s))
    np.add.at(counts, (cells, actions, next_cells), 1.0)
    reward_sum = np.zeros((n_s, n_a))
    np.add.at(reward_sum, (cells, actions), rewards)
    visits = counts.sum(axis=2)
    seen = visits > 0
    safe = np.maximum(visits, 1.0)
    frequencies = visits / np.maximum(visits.sum(axis=1, keepdims=True), 1.0)
    return counts / safe[..., None], reward_sum / safe, seen, frequencies


def optimal_policy(
    map_name_or_desc: MapSpec, p: float, horizon: int = DEFAULT_HORIZON
) -> np.ndarray:
    """Time-dependent optimal policy (horizon, S): ``policy[t, s]`` is the action at step t."""
    trans, reward, terminal, _ = transition_model(map_name_or_desc, p)
    return finite_horizon_value_iteration(trans, reward, terminal, horizon)[1]


def discounted_optimal_policy(
    trans: np.ndarray, reward: np.ndarray, terminal: np.ndarray, gamma: float
) -> np.ndarray:
    """The best *stationary* policy (S,) int of the gamma-discounted task (value iteration to
    convergence; ties to the lowest action). It ignores the time limit: the time-dependent
    optimum of :func:`finite_horizon_value_iteration` takes the short risky path when little
    time is left and this policy never does, so it is what a good behaviour that does not read
    the clock can be (issue 30: data whose best episodes are not optimal)."""
    n_s = trans.shape[0]
    values = np.zeros(n_s)
    for _ in range(100_000):
        q = reward + gamma * trans @ values
        q[terminal] = 0.0
        new = q.max(axis=1)
        done = np.abs(new - values).max() < 1e-12
        values = new
        if done:
            break
    return q.argmax(axis=1).astype(np.int64)


def optimal_success_probability(
    map_name_or_desc: MapSpec, p: float, horizon: int = DEFAULT_HORIZON
) -> float:
    """Exact probability that the best policy reaches the goal within ``horizon`` steps."""
    trans, reward, terminal, start = transition_model(map_name_or_desc, p)
    values, _ = finite_horizon_value_iteration(trans, reward, terminal, horizon)
    return float(start @ values[horizon])


def policy_success_probability(
    action_probs: np.ndarray, map_name_or_desc: MapSpec, p: float, horizon: int = DEFAULT_HORIZON
) -> float:
    """Exact success probability within ``horizon`` steps of a stochastic policy.

    ``action_probs`` is (S, A) for a stationary policy or (horizon, S, A) for a time-dependent
    one (a deterministic policy is a one-hot of its actions). Used for the random-policy reference
    ``ref_min_score`` and for the epsilon-greedy behaviour's expected success.
    """
    trans, reward, terminal, start = transition_model(map_name_or_desc, p)
    probs = np.asarray(action_probs, dtype=np.float64)
    if probs.ndim == 2:
        probs = np.broadcast_to(probs, (horizon, *probs.shape))
    values = np.zeros(trans.shape[0])
    for t in range(horizon - 1, -1, -1):
        q = reward + trans @ values
        q[terminal] = 0.0
        values = (probs[t] * q).sum(axis=1)
    return float(start @ values)


def shortest_path_policy(map_name_or_desc: MapSpec) -> np.ndarray:
    """The *risky* policy (S,) int: on the deterministic map (p = 1) each cell's action leads
    to the neighbour closest to a goal (breadth-first distances through frozen cells), ties to
    the lowest action index. Optimal at p = 1 only: it walks beside holes that a slip falls into.
    Cells with no path to a goal (and terminal cells) get action 0."""
    trans, _reward, terminal, _ = transition_model(map_name_or_desc, 1.0)
    letters = np.asarray([c for row in resolve_desc(map_name_or_desc) for c in row])
    n_s, n_a = trans.shape[:2]
    nxt = trans.argmax(axis=2)  # the deterministic successor of (s, a)
    dist = np.where(letters == "G", 0.0, np.inf)
    for _ in range(n_s):  # Bellman-Ford on unit edges: n_s rounds reach every cell
        step = np.where(letters[nxt] == "H", np.inf, dist[nxt]).min(axis=1) + 1.0
        dist = np.where(terminal, dist, np.minimum(dist, step))
    scores = np.where(letters[nxt] == "H", np.inf, dist[nxt])  # (S, A)
    policy = np.argmin(scores, axis=1)  # argmin returns the first (lowest) action on ties
    policy[terminal | ~np.isfinite(scores.min(axis=1))] = 0
    return policy.astype(np.int64)


def state_occupancy(
    action_probs: np.ndarray, map_name_or_desc: MapSpec, p: float, horizon: int = DEFAULT_HORIZON
) -> np.ndarray:
    """(horizon, S): the probability that an episode is still running and in cell s at step t,
    under ``action_probs`` ((S, A) or (horizon, S, A)), from the start distribution."""
    trans, _reward, terminal, start = transition_model(map_name_or_desc, p)
    probs = np.asarray(action_probs, dtype=np.float64)
    if probs.ndim == 2:
        probs = np.broadcast_to(probs, (horizon, *probs.shape))
    out = np.zeros((horizon, trans.shape[0]))
    d = start.astype(np.float64).copy()
    for t in range(horizon):
        d = np.where(terminal, 0.0, d)
        out[t] = d
        d = np.einsum("s,sa,sax->x", d, probs[t], trans)
    return out


__all__ = [
    "DEFAULT_HORIZON",
    "DEFAULT_P",
    "StochasticFrozenLakeEnv",
    "discounted_optimal_policy",
    "empirical_model",
    "finite_horizon_value_iteration",
    "optimal_policy",
    "optimal_success_probability",
    "policy_success_probability",
    "render_lake",
    "resolve_desc",
    "shortest_path_policy",
    "state_occupancy",
    "transition_model",
]
