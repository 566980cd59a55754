"""Recipe ``frozenlake``: an epsilon-greedy trained policy on stochastic FrozenLake.

The paper (section 4) and DoC collect FrozenLake data from a trained DQN made epsilon-greedy
(DoC uses epsilon 0.4). A 16-state task needs no network: the behaviour here is tabular
Q-learning, trained by sampling transitions of the true environment from every (state, action)
pair (synchronous Q-learning with a generative model: numpy, well under a second), and then made
epsilon-greedy. ``behaviour=optimal`` uses the exact finite-horizon optimal policy instead.
The references are exact: ``ref_min_score`` is the uniform random policy's success probability
within 100 steps, ``ref_max_score`` the optimal one (value iteration on the true model).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
from gymnasium.envs.toy_text.frozen_lake import MAPS

from d2t2.collect.common import (
    Collected,
    Recipe,
    default_dataset_id,
    describe_stats,
    episode_stats,
    id_part,
    rollout,
    short_hash,
)
from d2t2.envs import FROZENLAKE_ID
from d2t2.envs.frozenlake import (
    DEFAULT_HORIZON,
    finite_horizon_value_iteration,
    policy_success_probability,
    resolve_desc,
    transition_model,
)


@dataclass(frozen=True)
class FrozenLakeParams:
    p: float = 0.6
    """probability of the intended move; the rest splits over the two perpendicular moves"""
    map_name: str = "4x4"
    """4x4, 8x8, or custom rows joined by commas (SFFF,FHFH,FFFH,HFFG)"""
    epsilon: float = 0.4
    """probability of a uniform random action instead of the greedy one"""
    behaviour: Literal["qlearning", "optimal"] = "qlearning"
    q_sweeps: int = 2000
    """Q-learning sweeps; each samples one transition from every (state, action)"""
    gamma: float = 0.99
    """Q-learning discount"""

    def problems(self) -> dict[str, str]:
        out = {}
        if not 0.0 <= self.p <= 1.0:
            out["p"] = "must lie in [0, 1]"
        if not 0.0 <= self.epsilon <= 1.0:
            out["epsilon"] = "must lie in [0, 1]"
        if self.q_sweeps < 1:
            out["q_sweeps"] = "must be >= 1"
        if not 0.0 < self.gamma <= 1.0:
            out["gamma"] = "must lie in (0, 1]"
        try:
            resolve_desc(self.map_name)
        except ValueError as err:
            out["map_name"] = str(err)
        return out

    def env_kwargs(self) -> dict:
        if self.map_name in MAPS:
            return {"p": self.p, "map_name": self.map_name}
        return {"p": self.p, "desc": resolve_desc(self.map_name)}


def q_learning(
    map_name_or_desc, p: float, sweeps: int, gamma: float, rng: np.random.Generator
) -> np.ndarray:
    """Synchronous tabular Q-learning on transitions sampled from the true FrozenLake.

    Each sweep draws one next state for every (s, a) from the simulator's own transition table
    and applies a Q-learning update with a decaying step size ``(1 + k / 100) ** -0.7``. Returns
    Q (S, A); goal and hole rows stay 0 (absorbing).
    """
    trans, _reward, terminal, _ = transition_model(map_name_or_desc, p)
    letters = np.asarray([c for row in resolve_desc(map_name_or_desc) for c in row])
    goal = letters == "G"
    n_s, n_a, _ = trans.shape
    cumulative = np.cumsum(trans, axis=2)
    live = ~terminal
    q = np.zeros((n_s, n_a))
    for k in range(sweeps):
        u = rng.random((n_s, n_a, 1))
        nxt = np.minimum((cumulative < u).sum(axis=2), n_s - 1)
        target = goal[nxt] + gamma * np.where(terminal[nxt], 0.0, q.max(axis=1)[nxt])
        lr = (1.0 + k / 100.0) ** -0.7
        q[live] += lr * (target[live] - q[live])
    return q


def _collect(params: FrozenLakeParams, seed: int, episodes: int, advance) -> Collected:
    env = gym.make(FROZENLAKE_ID, **params.env_kwargs())
    desc = resolve_desc(params.map_name)
    horizon = env.spec.max_episode_steps or DEFAULT_HORIZON
    rng = np.random.default_rng(seed)
    trans, reward, terminal, start = transition_model(desc, params.p)
    values, optimal = finite_horizon_value_iteration(trans, reward, terminal, horizon)
    n_s, n_a = trans.shape[:2]

    if params.behaviour == "qlearning":
        q = q_learning(desc, params.p, params.q_sweeps, params.gamma, rng)
        greedy = np.broadcast_to(q.argmax(axis=1), (horizon, n_s))
        trained = f"tabular Q-learning ({params.q_sweeps} sweeps, gamma {params.gamma:g})"
    else:
        greedy = optimal
        trained = f"the exact {horizon}-step optimal policy (value iteration)"

    def behaviour(obs, t):
        if rng.random() < params.epsilon:
            return int(rng.integers(n_a))
        return int(greedy[min(t, horizon - 1), int(np.argmax(obs))])

    buffers = []
    for e in range(episodes):
        buffer, _ = rollout(env, behaviour, seed=seed if e == 0 else None)
        buffers.append(buffer)
        advance()

    greedy_probs = np.eye(n_a)[greedy]  # (H, S, A)
    behaviour_probs = (1 - params.epsilon) * greedy_probs + params.epsilon / n_a
    ref_max = float(start @ values[horizon])
    ref_min = policy_success_probability(np.full((n_s, n_a), 1.0 / n_a), desc, params.p, horizon)
    greedy_success = policy_success_probability(greedy_probs, desc, params.p, horizon)
    expected = policy_success_probability(behaviour_probs, desc, params.p, horizon)
    stats = episode_stats(FROZENLAKE_ID, buffers)
    description = (
        f"Stochastic FrozenLake ({FROZENLAKE_ID}), map {params.map_name}, p = {params.p:g} "
        f"(intended move; the rest splits over the two perpendicular moves), time limit "
        f"{horizon}. Behaviour: {trained}, epsilon-greedy with epsilon {params.epsilon:g}; "
        f"seed {seed}. Exact success probabilities within {horizon} steps: optimal "
        f"{ref_max:.4f} (ref_max_score), greedy behaviour {greedy_success:.4f}, epsilon-greedy "
        f"behaviour {expected:.4f}, uniform random {ref_min:.4f} (ref_min_score). "
        + describe_stats(stats)
    )
    return Collected(
        episodes=buffers,
        env=env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name=f"epsilon-greedy ({params.epsilon:g}) {params.behaviour}",
        description=description,
        extra={
            "stats": stats,
            "optimal_success": ref_max,
            "greedy_success": greedy_success,
            "behaviour_success_expected": expected,
        },
    )


def _default_id(params: FrozenLakeParams) -> str:
    if params.map_name in MAPS:
        tag = params.map_name
    else:
        rows = resolve_desc(params.map_name)
        tag = f"custom{len(rows)}x{len(rows[0])}_{short_hash(','.join(rows))}"
    return default_dataset_id(
        f"frozenlake-{tag}-p{id_part(params.p)}", params, in_stem=("p", "map_name")
    )


RECIPE = Recipe(
    name="frozenlake",
    summary="epsilon-greedy tabular Q-learning policy on stochastic FrozenLake",
    params=FrozenLakeParams,
    default_episodes=lambda params: 1000,
    default_id=_default_id,
    collect=_collect,
)
