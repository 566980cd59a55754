"""Recipe ``gambling``: the sure-thing-versus-bad-gamble MDP under a uniform behaviour policy.

Uniform behaviour makes every action sequence and every gamble outcome appear, so the dataset
holds both the luckiest returns (all gambles won) and the losses that make gambling bad in
expectation: return-conditioning is misled, a learned value function is not. ``state`` picks
what the next state shows of a decision (its choice, its outcome, or nothing; see
:mod:`d2t2.envs.gambling`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np

from d2t2.collect.common import (
    Collected,
    Recipe,
    default_dataset_id,
    describe_stats,
    episode_stats,
    rollout,
)
from d2t2.envs import GAMBLING_ID


@dataclass(frozen=True)
class GamblingParams:
    steps: int = 3
    sure: float = 1.0
    win: float = 5.0
    lose: float = -15.0
    p_win: float = 0.5
    state: Literal["choice", "outcome", "step"] = "choice"

    def problems(self) -> dict[str, str]:
        out = {}
        if self.steps < 1:
            out["steps"] = "must be >= 1"
        if not 0.0 < self.p_win < 1.0:
            out["p_win"] = "must lie strictly between 0 and 1, so both outcomes appear"
        if self.win <= self.sure:
            out["win"] = "must beat the sure reward, or the gamble never looks attractive"
        return out


def _collect(params: GamblingParams, seed: int, episodes: int, advance) -> Collected:
    env = gym.make(
        GAMBLING_ID,
        steps=params.steps,
        sure=params.sure,
        win=params.win,
        lose=params.lose,
        p_win=params.p_win,
        state=params.state,
    )
    rng = np.random.default_rng(seed)

    def uniform(_obs, _t):
        return int(rng.integers(2))

    buffers = []
    for e in range(episodes):
        buffer, _ = rollout(env, uniform, seed=seed if e == 0 else None)
        buffers.append(buffer)
        advance()

    core = env.unwrapped
    gamble_mean = core.gamble_expectation
    ref_min = core.expected_return(0.5)  # the uniform policy, exact
    ref_max = params.steps * max(params.sure, gamble_mean)  # the optimal policy, exact
    stats = episode_stats(GAMBLING_ID, buffers)
    shown = {
        "choice": "each choice is visible in the next state, its result is paid one step later "
        "and never shown (a final pay-out step pays the last decision)",
        "outcome": "each outcome is visible in the next state and paid one step later (a final "
        "pay-out step pays the last decision)",
        "step": "the state is the step index only",
    }[params.state]
    description = (
        f"Gambling MDP ({GAMBLING_ID}) with {params.steps} decisions: action 0 pays "
        f"{params.sure:g} for sure, action 1 pays {params.win:g} with probability {params.p_win:g} "
        f"else {params.lose:g} (expected {gamble_mean:g}); {shown}. Behaviour: uniform random actions, "
        f"seed {seed}. Optimal expected return {ref_max:g} (ref_max_score), uniform policy "
        f"{ref_min:g} (ref_min_score), luckiest return {params.steps * params.win:g}. "
        f"Success = positive episode return. " + describe_stats(stats)
    )
    return Collected(
        episodes=buffers,
        env=env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name="uniform random policy",
        description=description,
        extra={"stats": stats},
    )


RECIPE = Recipe(
    name="gambling",
    summary="sure +1 against a +5/-15 coin flip, uniform behaviour",
    params=GamblingParams,
    default_episodes=lambda params: 1000,
    default_id=lambda params: default_dataset_id("gambling", params),
    collect=_collect,
)
