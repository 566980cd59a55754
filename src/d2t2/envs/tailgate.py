"""Tailgate driving (paper section 4, Table 4), following SPLT's toy car (Villaflor et al., 2022).

An ego car follows a lead car on a straight road for 40 steps of 0.25 s (10 s). The state is
``[ego_x, ego_v, lead_x, lead_v]`` (m, m/s); the action is the ego's acceleration in
[-1, 1] m/s^2. Speeds are clipped to [0, 10] m/s.

Episode start (as SPLT): ego at x = 0 with v = 10; lead at x ~ U(10, 20) with v ~ U(7.5, 10).
With probability 0.5 the lead *stops*, otherwise it *goes*:

* goes: it accelerates at +1 m/s^2 up to 10 m/s for the whole episode;
* stops: there is a stop mark at ``MARK_X`` = 60 m. The lead sees it only when it is ``d_mark``
  metres ahead (the paper's stop-mark distance, 30 / 40 / 50 m) and then brakes hard, at the
  last possible moment, to stop ``STOP_MARGIN`` = 1 m before the mark: each step it applies the
  constant deceleration ``v^2 / (2 * remaining)`` that stops it exactly there (at most
  ``MAX_LEAD_BRAKE``). It waits 1 s and then goes on (+1 m/s^2). A short ``d_mark`` means a later,
  harder stop than the ego's 1 m/s^2 brakes can match (about 1.7 m/s^2 at 30 m from 10 m/s), so
  the same drivers crash more often: the data-quality knob of the paper's Table 4.

  SPLT places the mark at 70 m and always brakes at 1 m/s^2; an absolute mark at 30-50 m cannot
  be what the paper means, since an ego at 10 m/s needs 50 m to stop and every stopping episode
  would crash. With the mark at 60 m and ``d_mark`` >= 50, the lead brakes from the first step.

Crash: gap ``lead_x - ego_x <= 5`` m terminates the episode.

Reward (the paper's normalised distance, ``d / d_max``): each step pays the distance the ego
moved, divided by ``D_MAX`` = 100 m, the distance of a whole episode at top speed, so a full
episode at 10 m/s sums to 1 and returns are comparable across ``d_mark``. A crash adds
``-CRASH_PENALTY`` = -1: SPLT's penalty (v_max * 10 s = 100 m) in the same units.

``info["outcome"]`` is ``"crash"`` or ``"time"`` on the last step; ``info["gap"]`` and
``info["lead_stops"]`` are always present. ``render()`` (``render_mode="rgb_array"``) draws the
episode so far: both positions and the gap over time.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

DT = 0.25
HORIZON = 40
V_MAX = 10.0
CRASH_GAP = 5.0
MARK_X = 60.0
STOP_MARGIN = 1.0
STOP_WAIT_STEPS = 4  # 1 s standing at the mark before going on
LEAD_ACCEL = 1.0
MAX_LEAD_BRAKE = 8.0
D_MAX = V_MAX * HORIZON * DT  # 100 m: a full episode at top speed
CRASH_PENALTY = 1.0
DEFAULT_D_MARK = 50.0

_CRUISE, _BRAKE, _STOPPED, _GO = range(4)


class TailgateEnv(gym.Env):
    """The tailgate task; see the module docstring for the exact dynamics and reward."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, d_mark: float = DEFAULT_D_MARK, render_mode: str | None = None) -> None:
        d_mark = float(d_mark)
        if not STOP_MARGIN < d_mark <= MARK_X + 40.0:
            raise ValueError(f"d_mark must lie in ({STOP_MARGIN}, {MARK_X + 40.0}] m, got {d_mark}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.d_mark = d_mark
        self.render_mode = render_mode
        # Positions never exceed 20 + 10 * 10 = 120 m; 200 leaves room.
        self.observation_space = spaces.Box(
            low=np.zeros(4, dtype=np.float32),
            high=np.array([200.0, V_MAX, 200.0, V_MAX], dtype=np.float32),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._state = np.zeros(4)
        self._t = 0
        self._phase = _CRUISE
        self._waited = 0
        self.lead_stops = False
        self._history: list[np.ndarray] = []

    # --- gymnasium API ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Options: ``lead_stops`` (bool) forces the scenario, ``d_mark`` (m) changes the mark
        distance for this and later episodes."""
        super().reset(seed=seed)
        options = options or {}
        if "d_mark" in options:
            self.d_mark = float(options["d_mark"])
        lead_x = 10.0 + 10.0 * self.np_random.random()
        lead_v = V_MAX * (0.75 + 0.25 * self.np_random.random())
        stops = self.np_random.random() < 0.5
        self.lead_stops = bool(options.get("lead_stops", stops))
        self._state = np.array([0.0, V_MAX, lead_x, lead_v])
        self._t = 0
        self._phase = _CRUISE
        self._waited = 0
        self._history = [self._state.copy()]
        return self._obs(), self._info()

    def step(self, action):
        accel = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        ego_x, ego_v, lead_x, lead_v = self._state
        lead_a = self._lead_acceleration(lead_x, lead_v)

        # Explicit Euler as in SPLT: positions move with the old speed.
        new_ego_x = ego_x + DT * ego_v
        ego_v = float(np.clip(ego_v + DT * accel, 0.0, V_MAX))
        lead_x = lead_x + DT * lead_v
        lead_v = float(np.clip(lead_v + DT * lead_a, 0.0, V_MAX))
        if self._phase == _BRAKE and (lead_v <= 0.05 or self._stop_x - lead_x <= 0.05):
            lead_v, self._phase = 0.0, _STOPPED

        self._state = np.array([new_ego_x, ego_v, lead_x, lead_v])
        self._t += 1
        self._history.append(self._state.copy())

        reward = (new_ego_x - ego_x) / D_MAX
        crashed = lead_x - new_ego_x <= CRASH_GAP
        if crashed:
            reward -= CRASH_PENALTY
        truncated = not crashed and self._t >= HORIZON
        info = self._info()
        if crashed or truncated:
            info["outcome"] = "crash" if crashed else "time"
        return self._obs(), float(reward), bool(crashed), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_episode(np.asarray(self._history), self._stop_x if self.lead_stops else None)

    # --- internals --------------------------------------------------------------------------

    @property
    def _stop_x(self) -> float:
        return MARK_X - STOP_MARGIN

    def _lead_acceleration(self, lead_x: float, lead_v: float) -> float:
        if self._phase == _CRUISE and self.lead_stops and MARK_X - lead_x <= self.d_mark:
            self._phase = _BRAKE
        if self._phase == _BRAKE:
            remaining = max(self._stop_x - lead_x, 1e-3)
            return -min(lead_v * lead_v / (2.0 * remaining), MAX_LEAD_BRAKE)
        if self._phase == _STOPPED:
            self._waited += 1
            if self._waited > STOP_WAIT_STEPS:
                self._phase = _GO
            return 0.0
        return LEAD_ACCEL

    def _obs(self) -> np.ndarray:
        return self._state.astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {"gap": float(self._state[2] - self._state[0]), "lead_stops": self.lead_stops}


def render_episode(history: np.ndarray, stop_x: float | None = None) -> np.ndarray:
    """Draw positions and gap over time of a (T+1, 4) state history as an RGB uint8 array.

    Uses matplotlib's Agg canvas directly (no pyplot), so it works headless and leaves no global
    figure state behind.
    """
    # matplotlib only when rendering: making the env does not import it.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    times = np.arange(len(history)) * DT
    fig = Figure(figsize=(6.4, 4.8), dpi=80)
    canvas = FigureCanvasAgg(fig)
    ax_pos, ax_gap = fig.subplots(2, 1, sharex=True)
    ax_pos.plot(times, history[:, 0], label="ego")
    ax_pos.plot(times, history[:, 2], label="lead")
    if stop_x is not None:
        ax_pos.axhline(MARK_X, color="red", linestyle="--", linewidth=1, label="stop mark")
    ax_pos.set_ylabel("position (m)")
    ax_pos.legend(loc="upper left", fontsize="small")
    ax_gap.plot(times, history[:, 2] - history[:, 0], color="black")
    ax_gap.axhline(CRASH_GAP, color="red", linestyle=":", linewidth=1)
    ax_gap.set_ylabel("gap (m)")
    ax_gap.set_xlabel("time (s)")
    ax_gap.set_xlim(0.0, HORIZON * DT)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


__all__ = [
    "CRASH_GAP",
    "CRASH_PENALTY",
    "DT",
    "D_MAX",
    "HORIZON",
    "MARK_X",
    "TailgateEnv",
    "V_MAX",
    "render_episode",
]
