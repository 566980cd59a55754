"""A tiny stochastic MDP where the luckiest returns come from the worst action.

The smallest case where conditioning on returns-to-go misleads and a value function does not
(the paper's argument of section 2 for stochastic tasks): at each of ``steps`` decisions the agent
chooses

* action 0, *sure*: reward ``sure`` (default +1);
* action 1, *gamble*: reward ``win`` (+5) with probability ``p_win`` (0.5), else ``lose`` (-15).

With the defaults the gamble's expected reward is 0.5 * 5 + 0.5 * (-15) = -5 against a sure +1,
so the optimal policy always takes the sure reward (expected return ``steps * sure`` = 3), while
the highest returns in any dataset (15 = three gambles won) come only from gambling: a Decision
Transformer conditioned on the top return gambles, a value-conditioned policy does not.

Two observation designs (``reveal_outcome``):

* ``True`` (default): the outcome of each decision is *visible* in the next state and paid on the
  next step. The observation is two one-hots side by side, the step index (``steps + 2`` slots:
  decisions ``0..steps-1``, the pay-out step ``steps``, the terminal observation ``steps + 1``)
  and the *pending* outcome (4 slots: none, sure, won, lost), ``Box(0, 1, (steps + 6,))``.
  Decision k's reward is paid at step k + 1, so step 0 pays 0 and one last pay-out step (its
  action is ignored) pays the last decision: an episode lasts ``steps + 1`` steps and still pays
  every decision. States now differ in value by what the agent did - V(pending won) > V(pending
  sure) > V(pending lost) at the same step - which is what steering guidance (a desired *state*,
  paper eq. 4) needs to carry information about the action.
* ``False``: the state is the step index only, ``Box(0, 1, (steps + 1,))`` (the last slot is the
  terminal observation), each decision is paid at once and the episode ends after the last
  decision. Every state's value then depends on time alone, so a desired future state says
  nothing about the action (D2T2 reduces to behaviour cloning there; docs/methods.md).

``info["outcome"]`` at the end: ``"success"`` if the episode return is positive, else
``"failure"`` (the same rule as :func:`d2t2.envs.outcomes.episode_outcome`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

SURE, GAMBLE = 0, 1
#: The pending-outcome slots of the ``reveal_outcome`` observation.
OUTCOMES = ("none", "sure", "won", "lost")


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
        reveal_outcome: bool = True,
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
        self.reveal_outcome = bool(reveal_outcome)
        self.render_mode = render_mode
        obs_dim = self.steps + 2 + len(OUTCOMES) if self.reveal_outcome else self.steps + 1
        self.observation_space = spaces.Box(0.0, 1.0, (obs_dim,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._t = 0
        self._return = 0.0
        self._last: str = ""
        self._pending = "none"

    @property
    def episode_length(self) -> int:
        """Steps per episode: the decisions, plus the pay-out step with ``reveal_outcome``."""
        return self.steps + 1 if self.reveal_outcome else self.steps

    @property
    def gamble_expectation(self) -> float:
        """Expected reward of one gamble (-5 with the defaults)."""
        return self.p_win * self.win + (1.0 - self.p_win) * self.lose

    def expected_return(self, p_gamble: float) -> float:
        """Expected episode return of a policy that gambles with probability ``p_gamble`` at each
        step (0 = optimal when ``sure`` beats the gamble's expectation, 0.5 = uniform)."""
        per_step = (1.0 - p_gamble) * self.sure + p_gamble * self.gamble_expectation
        return self.steps * per_step

    def outcome_reward(self, outcome: str) -> float:
        return {"none": 0.0, "sure": self.sure, "won": self.win, "lost": self.lose}[outcome]

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        obs[self._t] = 1.0
        if self.reveal_outcome:
            obs[self.steps + 2 + OUTCOMES.index(self._pending)] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._t = 0
        self._return = 0.0
        self._last = ""
        self._pending = "none"
        return self._obs(), {}

    def step(self, action):
        if self._t >= self.episode_length:
            raise RuntimeError("step() called after the episode ended; call reset()")
        action = int(action)
        decision = self._t < self.steps  # False on the pay-out step, whose action is ignored
        outcome = "none"
        if decision and action == GAMBLE:
            outcome = "won" if self.np_random.random() < self.p_win else "lost"
            self._last = f"gamble {outcome}"
        elif decision:
            outcome = "sure"
            self._last = "sure"
        if self.reveal_outcome:
            reward = self.outcome_reward(self._pending)  # the previous decision, paid now
            self._pending = outcome
        else:
            reward = self.outcome_reward(outcome)
        self._t += 1
        self._return += reward
        terminated = self._t >= self.episode_length
        info: dict[str, Any] = {"gambled": decision and action == GAMBLE}
        if terminated:
            info["outcome"] = "success" if self._return > 0 else "failure"
        return self._obs(), float(reward), terminated, False, info

    def render(self):
        if self.render_mode == "ansi":
            return (
                f"step {self._t}/{self.episode_length}, last: {self._last or '-'}, "
                f"return {self._return:g}\n"
            )
        return None


__all__ = ["GAMBLE", "OUTCOMES", "SURE", "GamblingEnv"]
