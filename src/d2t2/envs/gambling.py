"""A tiny stochastic MDP where the luckiest returns come from the worst action.

The smallest case where conditioning on returns-to-go misleads and a value function does not
(the paper's argument of section 2 for stochastic tasks): at each of ``steps`` decisions the agent
chooses

* action 0, *sure*: reward ``sure`` (default +1);
* action 1, *gamble*: reward ``win`` (+5) with probability ``p_win`` (0.5), else ``lose`` (-15).

With the defaults the gamble's expected reward is 0.5 * 5 + 0.5 * (-15) = -5 against a sure +1,
so the optimal policy always takes the sure reward (expected return ``steps * sure`` = 3), while
the highest returns in any dataset (15 = three gambles won) come only from gambling: a Decision
Transformer conditioned on the top return gambles, a value-conditioned policy does not. The
state is the step index only, so the outcome of a gamble never changes what comes next.

Observation: one-hot of the step index, ``Box(0, 1, (steps + 1,), float32)`` (the last slot is the
final, terminal observation). The episode terminates after the last decision.
``info["outcome"]`` at the end: ``"success"`` if the episode return is positive, else
``"failure"`` (the same rule as :func:`d2t2.envs.outcomes.episode_outcome`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

SURE, GAMBLE = 0, 1


class GamblingEnv(gym.Env):
    """``steps`` repeated choices between a sure reward and a bad gamble; see the module doc."""

    metadata = {"render_modes": ["ansi"], "render_fps": 1}

    def __init__(
        self,
        steps: int = 3,
        sure: float = 1.0,
        win: float = 5.0,
        lose: float = -15.0,
        p_win: float = 0.5,
        render_mode: str | None = None,
    ) -> None:
        if int(steps) < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if not 0.0 < float(p_win) < 1.0:
            raise ValueError(f"p_win must lie in (0, 1) so both outcomes occur, got {p_win}")
        self.steps = int(steps)
        self.sure, self.win, self.lose, self.p_win = (
            float(sure),
            float(win),
            float(lose),
            float(p_win),
        )
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0.0, 1.0, (self.steps + 1,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._t = 0
        self._return = 0.0
        self._last: str = ""

    @property
    def gamble_expectation(self) -> float:
        """Expected reward of one gamble (-5 with the defaults)."""
        return self.p_win * self.win + (1.0 - self.p_win) * self.lose

    def expected_return(self, p_gamble: float) -> float:
        """Expected episode return of a policy that gambles with probability ``p_gamble`` at each
        step (0 = optimal when ``sure`` beats the gamble's expectation, 0.5 = uniform)."""
        per_step = (1.0 - p_gamble) * self.sure + p_gamble * self.gamble_expectation
        return self.steps * per_step

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.steps + 1, dtype=np.float32)
        obs[self._t] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._return = 0.0
        self._last = ""
        return self._obs(), {}

    def step(self, action):
        if self._t >= self.steps:
            raise RuntimeError("step() called after the episode ended; call reset()")
        action = int(action)
        if action == GAMBLE:
            won = bool(self.np_random.random() < self.p_win)
            reward = self.win if won else self.lose
            self._last = "gamble won" if won else "gamble lost"
        else:
            reward = self.sure
            self._last = "sure"
        self._t += 1
        self._return += reward
        terminated = self._t >= self.steps
        info: dict[str, Any] = {"gambled": action == GAMBLE}
        if terminated:
            info["outcome"] = "success" if self._return > 0 else "failure"
        return self._obs(), float(reward), terminated, False, info

    def render(self):
        if self.render_mode == "ansi":
            return (
                f"step {self._t}/{self.steps}, last: {self._last or '-'}, return {self._return:g}\n"
            )
        return None


__all__ = ["GAMBLE", "SURE", "GamblingEnv"]
