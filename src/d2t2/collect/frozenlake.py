"""Recipe ``frozenlake``: an epsilon-greedy trained policy on stochastic FrozenLake.

The paper (section 4) and DoC collect FrozenLake data from a trained DQN made epsilon-greedy
(DoC uses epsilon 0.4). A 16-state task needs no network: the behaviour here is tabular
Q-learning, trained by sampling transitions of the true environment from every (state, action)
pair (synchronous Q-learning with a generative model: numpy, well under a second), and then made
epsilon-greedy. Behaviours:

* ``qlearning`` (default): Q-learning for ``q_sweeps`` sweeps (2000), epsilon 0.4 (DoC). Its
  greedy policy is already 75-91% of the optimum, so every method clones it (docs/results.md);
* ``weak``: the same Q-learning stopped after ``weak_sweeps`` (20) sweeps: a poor greedy
  policy, epsilon 0.4, so value-based methods have room above the behaviour;
* ``mixture``: each episode follows, with probability ``risky_share`` (0.8), the *risky*
  policy - the shortest path on the deterministic map, optimal only at p = 1, it walks beside
  holes - and otherwise the *good* one; both epsilon-greedy with epsilon 0.1, 2000 episodes.
  The risky path is sometimes lucky, so the top returns do not tell the good actions from the
  lucky ones (issue 16). ``good="optimal"`` (default): the good policy is the exact
  time-dependent optimum, so cloning its episodes is enough; ``good="stationary"``: the best
  stationary policy of the ``gamma``-discounted task (it never takes the short risky path when
  little time is left, 0.7245 of 0.822 at p = 0.6), so a method must improve on the best
  behaviour in the data to approach the optimum (issue 30);
* ``optimal``: the exact finite-horizon optimal policy, epsilon 0.4.

The references are exact: ``ref_min_score`` is the uniform random policy's success probability
within 100 steps, ``ref_max_score`` the optimal one (value iteration on the true model). The
metadata records the exact success of every behaviour involved (greedy and epsilon-greedy), by
policy evaluation on the true model.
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
    discounted_optimal_policy,
    finite_horizon_value_iteration,
    policy_success_probability,
    resolve_desc,
    shortest_path_policy,
    state_occupancy,
    transition_model,
)

BEHAVIOURS = ("qlearning", "weak", "mixture", "optimal")
GOOD_POLICIES = ("optimal", "stationary")
#: epsilon when none is given: DoC's 0.4, and 0.1 for the mixture (issue 16)
DEFAULT_EPSILON = {"qlearning": 0.4, "weak": 0.4, "optimal": 0.4, "mixture": 0.1}


@dataclass(frozen=True)
class FrozenLakeParams:
    p: float = 0.6
    """probability of the intended move; the rest splits over the two perpendicular moves"""
    map_name: str = "4x4"
    """4x4, 8x8, or custom rows joined by commas (SFFF,FHFH,FFFH,HFFG)"""
    epsilon: float | None = None
    """probability of a uniform random action instead of the greedy one (default: 0.4, and
    0.1 for the mixture)"""
    behaviour: Literal["qlearning", "weak", "mixture", "optimal"] = "qlearning"
    q_sweeps: int = 2000
    """Q-learning sweeps; each samples one transition from every (state, action)"""
    gamma: float = 0.99
    """Q-learning discount"""
    weak_sweeps: int = 20
    """Q-learning sweeps of the ``weak`` behaviour"""
    risky_share: float = 0.8
    """share of the ``mixture``'s episodes that follow the risky shortest path"""
    good: Literal["optimal", "stationary"] = "optimal"
    """the ``mixture``'s good policy: the time-dependent optimum, or the best stationary policy
    of the ``gamma``-discounted task"""

    @property
    def eps(self) -> float:
        return DEFAULT_EPSILON[self.behaviour] if self.epsilon is None else float(self.epsilon)

    def problems(self) -> dict[str, str]:
        out = {}
        if not 0.0 <= self.p <= 1.0:
            out["p"] = "must lie in [0, 1]"
        if self.epsilon is not None and not 0.0 <= self.epsilon <= 1.0:
            out["epsilon"] = "must lie in [0, 1]"
        if self.q_sweeps < 1:
            out["q_sweeps"] = "must be >= 1"
        if self.weak_sweeps < 1:
            out["weak_sweeps"] = "must be >= 1"
        if not 0.0 <= self.risky_share <= 1.0:
            out["risky_share"] = "must lie in [0, 1]"
        if not 0.0 < self.gamma <= 1.0:
            out["gamma"] = "must lie in (0, 1]"
        if self.good not in GOOD_POLICIES:
            out["good"] = f"must be one of {', '.join(GOOD_POLICIES)}"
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


def _eps_greedy(greedy: np.ndarray, eps: float) -> np.ndarray:
    """(H, S) actions -> (H, S, A) epsilon-greedy action probabilities."""
    n_a = 4
    return (1.0 - eps) * np.eye(n_a)[greedy] + eps / n_a


def _mixture_greedy(parts: list[tuple[float, np.ndarray]], desc, p: float, horizon: int):
    """The greedy Markov policy of a mixture of policies (H, S): at each (t, s) the action the
    mixture takes most often there, weighting each part by its share and its occupancy. What a
    perfect behaviour cloner that reads (s, t) gets with greedy decoding."""
    weighted = sum(
        share * state_occupancy(probs, desc, p, horizon)[..., None] * probs
        for share, probs in parts
    )
    return weighted.argmax(axis=-1)


@dataclass(frozen=True)
class _Lake:
    """One FrozenLake's true model: its map, time limit and exact optimum (value iteration)."""

    desc: list[str]
    p: float
    horizon: int
    start: np.ndarray  # (S,) start-state distribution
    values: np.ndarray  # (H+1, S) optimal success probability with t steps left
    optimal: np.ndarray  # (H, S) the optimal policy's actions
    n_s: int
    n_a: int

    @classmethod
    def of(cls, params: FrozenLakeParams, horizon: int) -> _Lake:
        desc = resolve_desc(params.map_name)
        trans, reward, terminal, start = transition_model(desc, params.p)
        values, optimal = finite_horizon_value_iteration(trans, reward, terminal, horizon)
        n_s, n_a = trans.shape[:2]
        return cls(desc, params.p, horizon, start, values, optimal, n_s, n_a)

    def success(self, probs: np.ndarray) -> float:
        """Exact success probability within the time limit of a policy's action probabilities."""
        return policy_success_probability(probs, self.desc, self.p, self.horizon)

    def greedy_success(self, greedy: np.ndarray, epsilon: float = 0.0) -> float:
        return self.success(_eps_greedy(greedy, epsilon))


@dataclass(frozen=True)
class _Behaviour:
    """The greedy policies the episodes follow, epsilon aside, and each one's share of them."""

    policies: list[np.ndarray]  # (H, S) actions each
    shares: list[float]
    trained: str  # how the policies were obtained, for the description
    facts: dict  # exact figures of the mixture's parts, for the metadata

    @property
    def mixed(self) -> bool:
        return len(self.policies) > 1


def _behaviour(params: FrozenLakeParams, lake: _Lake, rng: np.random.Generator) -> _Behaviour:
    if params.behaviour in ("qlearning", "weak"):
        sweeps = params.q_sweeps if params.behaviour == "qlearning" else params.weak_sweeps
        q = q_learning(lake.desc, params.p, sweeps, params.gamma, rng)
        return _Behaviour(
            policies=[np.broadcast_to(q.argmax(axis=1), (lake.horizon, lake.n_s))],
            shares=[1.0],
            trained=f"tabular Q-learning ({sweeps} sweeps, gamma {params.gamma:g})",
            facts={},
        )
    if params.behaviour == "optimal":
        return _Behaviour(
            policies=[lake.optimal],
            shares=[1.0],
            trained=f"the exact {lake.horizon}-step optimal policy (value iteration)",
            facts={},
        )
    risky = np.broadcast_to(shortest_path_policy(lake.desc), (lake.horizon, lake.n_s))
    if params.good == "optimal":
        good, good_text = lake.optimal, f"the exact {lake.horizon}-step optimal policy"
    else:
        trans, reward, terminal, _ = transition_model(lake.desc, lake.p)
        stationary = discounted_optimal_policy(trans, reward, terminal, params.gamma)
        good = np.broadcast_to(stationary, (lake.horizon, lake.n_s))
        good_text = f"the best stationary policy (discount {params.gamma:g})"
    return _Behaviour(
        policies=[risky, good],
        shares=[params.risky_share, 1.0 - params.risky_share],
        trained=(
            f"a mixture: {params.risky_share:g} of the episodes follow the risky shortest path "
            f"of the deterministic map, the rest {good_text}"
        ),
        facts={
            "risky_share": params.risky_share,
            "good": params.good,
            "risky_success": lake.greedy_success(risky),
            "risky_success_expected": lake.greedy_success(risky, params.eps),
            "good_success": lake.greedy_success(good),
            "good_success_expected": lake.greedy_success(good, params.eps),
        },
    )


def _epsilon_greedy_actor(greedy: np.ndarray, eps: float, lake: _Lake, rng: np.random.Generator):
    def act(obs, t):
        if rng.random() < eps:
            return int(rng.integers(lake.n_a))
        return int(greedy[min(t, lake.horizon - 1), int(np.argmax(obs))])

    return act


def _roll_episodes(
    env, behaviour: _Behaviour, eps: float, lake: _Lake, rng, seed: int, episodes: int, advance
) -> tuple[list, list[int]]:
    """The episodes' buffers and the index of the policy each one followed. One generator draws
    the part, then the actions, episode after episode: the same seed gives the same data."""
    buffers, followed = [], []
    for e in range(episodes):
        part = 0 if not behaviour.mixed else int(rng.random() >= behaviour.shares[0])
        followed.append(part)
        actor = _epsilon_greedy_actor(behaviour.policies[part], eps, lake, rng)
        buffer, _ = rollout(env, actor, seed=seed if e == 0 else None)
        buffers.append(buffer)
        advance()
    return buffers, followed


def _description(
    params: FrozenLakeParams,
    seed: int,
    lake: _Lake,
    behaviour: _Behaviour,
    stats,
    *,
    ref_max: float,
    ref_min: float,
    greedy_success: float,
    expected: float,
) -> str:
    facts, horizon = behaviour.facts, lake.horizon
    parts_text = ""
    if params.behaviour == "mixture":
        parts_text = (
            f"risky path {facts['risky_success']:.4f} greedy / "
            f"{facts['risky_success_expected']:.4f} epsilon-greedy, good policy "
            f"{facts['good_success']:.4f} / {facts['good_success_expected']:.4f}, "
        )
    return (
        f"Stochastic FrozenLake ({FROZENLAKE_ID}), map {params.map_name}, p = {params.p:g} "
        f"(intended move; the rest splits over the two perpendicular moves), time limit "
        f"{horizon}. Behaviour: {behaviour.trained}, epsilon-greedy with epsilon {params.eps:g}; "
        f"seed {seed}. Exact success probabilities within {horizon} steps: optimal "
        f"{ref_max:.4f} (ref_max_score), {parts_text}greedy behaviour {greedy_success:.4f}, "
        f"epsilon-greedy behaviour {expected:.4f}, uniform random {ref_min:.4f} "
        "(ref_min_score). " + describe_stats(stats)
    )


def _collect(params: FrozenLakeParams, seed: int, episodes: int, advance) -> Collected:
    env = gym.make(FROZENLAKE_ID, **params.env_kwargs())
    lake = _Lake.of(params, env.spec.max_episode_steps or DEFAULT_HORIZON)
    rng = np.random.default_rng(seed)
    eps = params.eps
    behaviour = _behaviour(params, lake, rng)
    buffers, followed = _roll_episodes(env, behaviour, eps, lake, rng, seed, episodes, advance)

    parts = [
        (w, _eps_greedy(g, eps)) for w, g in zip(behaviour.shares, behaviour.policies, strict=True)
    ]
    greedy = (
        _mixture_greedy(parts, lake.desc, params.p, lake.horizon)
        if behaviour.mixed
        else behaviour.policies[0]
    )
    ref_max = float(lake.start @ lake.values[lake.horizon])
    ref_min = lake.success(np.full((lake.n_s, lake.n_a), 1.0 / lake.n_a))
    greedy_success = lake.greedy_success(greedy)
    expected = sum(w * lake.success(probs) for w, probs in parts)
    facts = dict(behaviour.facts)
    if behaviour.mixed:
        facts["risky_episodes"] = int(len(followed) - sum(followed))
    stats = episode_stats(FROZENLAKE_ID, buffers)
    description = _description(
        params,
        seed,
        lake,
        behaviour,
        stats,
        ref_max=ref_max,
        ref_min=ref_min,
        greedy_success=greedy_success,
        expected=expected,
    )
    return Collected(
        episodes=buffers,
        env=env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name=f"epsilon-greedy ({eps:g}) {params.behaviour}",
        description=description,
        extra={
            "stats": stats,
            "optimal_success": ref_max,
            "greedy_success": greedy_success,
            "behaviour_success_expected": expected,
            "epsilon": eps,
            **facts,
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
    default_episodes=lambda params: 2000 if params.behaviour == "mixture" else 1000,
    default_id=_default_id,
    collect=_collect,
)
