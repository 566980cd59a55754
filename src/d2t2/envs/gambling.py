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

Three observation designs (``state``):

* ``"choice"`` (default): the *choice* of each decision is visible in the next state and its
  result is paid on the next step, but never shown. The observation is two one-hots side by
  side, the step index (``steps + 2`` slots: decisions ``0..steps-1``, the pay-out step
  ``steps``, the terminal observation ``steps + 1``) and the pending choice (3 slots: none,
  sure, gamble), ``Box(0, 1, (steps + 5,))``. Decision k's reward is paid at step k + 1, so
  step 0 pays 0 and one last pay-out step (its action is ignored) pays the last decision: an
  episode lasts ``steps + 1`` steps and still pays every decision. A state's value then says
  what the agent chose - V(pending sure) > V(pending gamble) at the same step - and not how
  lucky it was: the luck is in the rewards only, the classic stochastic-reward setting.
* ``"outcome"``: the same, but the pending slot shows the *result* (4 slots: none, sure, won,
  lost), ``Box(0, 1, (steps + 6,))``: V(pending won) > V(pending sure) > V(pending lost), so
  the luck is visible in the states as well (eq. 4 then picks lucky states; docs/methods.md).
* ``"step"``: the step index only, ``Box(0, 1, (steps + 1,))`` (the last slot is the terminal
  observation), each decision is paid at once and the episode ends after the last decision.
  Every state's value then depends on time alone, so a desired future state says nothing about
  the action (D2T2 reduces to behaviour cloning there; docs/methods.md).

``info["outcome"]`` at the end: ``"success"`` if the episode return is positive, else
``"failure"`` (the same rule as :func:`d2t2.envs.outcomes.episode_outcome`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

SURE, GAMBLE = 0, 1
#: The pending slots of the ``"outcome"`` and ``"choice"`` observations.
OUTCOMES = ("none", "sure", "won", "lost")
CHOICES = ("none", "sure", "gamble")
STATES = ("choice", "outcome", "step")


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
        state: str = "choice",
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
        if state not in STATES:
            raise ValueError(f"state must be one of {STATES}, got {state!r}")
        self.state = state
        self.render_mode = render_mode
        self.pending_slots = {"choice": CHOICES, "outcome": OUTCOMES, "step": ()}[state]
        obs_dim = self.steps + 1 + (1 + len(self.pending_slots) if self.pending_slots else 0)
        self.observation_space = spaces.Box(0.0, 1.0, (obs_dim,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._t = 0
        self._return = 0.0
        self._last: str = ""
        self._pending = "none"

    @property
    def episode_length(self) -> int:
        """Steps per episode: the decisions, plus the pay-out step unless ``state="step"``."""
        return self.steps if self.state == "step" else self.steps + 1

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
        if self.pending_slots:
            shown = self._pending
            if self.state == "choice" and shown in ("won", "lost"):
                shown = "gamble"
            obs[self.steps + 2 + self.pending_slots.index(shown)] = 1.0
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
        if self.state != "step":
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
