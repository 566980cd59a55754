"""Steering-guidance labels (paper eq. 4, Algorithm 1 lines 3-9).

For every step t of an episode s_0 .. s_T (T transitions, s_T the final observation)

    G_t = s_{j*},   j* = argmax_{j in (t, T]} gamma^(j-t) V(s_j),   earliest j on ties,

so the last step (t = T-1) maps to s_T (Algorithm 1, line 8).

Algorithm (O(T), one backward pass). Let b_t be the earliest argmax over (t, T]. Multiplying
every score by the positive constant gamma^-t does not change the order of the candidates, so
the order of gamma^(j-t) V_j over j is the same for every t; hence

    b_{T-1} = T,    b_t = t+1 if gamma^1 V_{t+1} >= gamma^(b-t) V_b else b,   with b = b_{t+1}.

Ties go to the earliest j by induction: if t+1 scores at least the maximum over (t+1, T] it is
a maximiser and no earlier candidate exists; otherwise every maximiser over (t, T] lies in
(t+1, T] and b_{t+1} is the earliest of them. Dividing the comparison by gamma^(t+1-t) gives
``V_{t+1} >= gamma^(b-t-1) V_b``: only *relative* powers gamma^d appear, never gamma^j, so
there is no underflow from the episode's length. When gamma^d V_b itself is below the smallest
normal float (a far-away best, e.g. d = 5000 with gamma = 0.7) it is compared by sign and
logarithm instead, so a tiny positive score still beats zero and a tiny negative one still
beats a larger negative one: the result is exact for negative values and zeros too.
"""

from __future__ import annotations

import math
import sys

import numpy as np

_TINY = sys.float_info.min  # smallest normal float64


def _candidate_wins(v_j: float, v_b: float, d: int, gamma: float, log_gamma: float) -> bool:
    """``v_j >= gamma^d * v_b`` (d >= 1), exact in sign even when gamma^d underflows."""
    scaled = v_b * gamma**d  # pow, not exp(d log gamma): exact for dyadic gamma, so ties tie
    if v_b == 0.0 or abs(scaled) >= _TINY:
        return v_j >= scaled
    # gamma^d * v_b is a nonzero number too small for a float: decide by sign, then by logs.
    log_scaled = math.log(abs(v_b)) + d * log_gamma
    if v_b > 0.0:
        return v_j > 0.0 and math.log(v_j) >= log_scaled
    return v_j >= 0.0 or math.log(-v_j) <= log_scaled


def steering_indices(values: np.ndarray, gamma: float) -> np.ndarray:
    """Eq. 4 for one episode: ``values`` = V(s_0) .. V(s_T), shape (T+1,); returns int64 (T,)
    whose entry t is the earliest ``j in (t, T]`` maximising ``gamma^(j-t) V(s_j)``."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or values.size < 2:
        raise ValueError(f"values must be V(s_0..s_T) with T >= 1, got shape {values.shape}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    if not np.isfinite(values).all():
        raise ValueError("values contain NaN or inf: the value stage diverged")
    T = values.size - 1
    v = values.tolist()  # Python floats: this loop is ~10x faster than indexing an ndarray
    log_gamma = math.log(gamma)
    out = [0] * T
    best = T
    out[T - 1] = T
    for t in range(T - 2, -1, -1):
        j = t + 1
        if _candidate_wins(v[j], v[best], best - j, gamma, log_gamma):
            best = j
        out[t] = best
    return np.asarray(out, dtype=np.int64)


def guidance_targets(
    values: np.ndarray,
    final_values: np.ndarray,
    next_observations: np.ndarray,
    episode_starts: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """The ``guidance_target`` label column: G_t = s_{j*} for every row (eq. 4).

    values: (N,) V(s_t) of every row; final_values: (E,) V of each episode's final observation
    s_T (for a *terminated* episode pass what V should mean there: the IQL critic never trains
    on terminal states, so 0 - no future reward - is the usual choice); next_observations:
    (N, obs_dim); episode_starts: (E+1,) row offsets. Returns float32 (N, obs_dim).

    Within an episode starting at row a, s_j = next_observations[a + j - 1] for every j >= 1
    (including s_T, the final observation), so G_t = next_observations[a + j* - 1].
    """
    values = np.asarray(values, dtype=np.float64)
    final_values = np.asarray(final_values, dtype=np.float64)
    starts = np.asarray(episode_starts, dtype=np.int64)
    n_episodes = starts.size - 1
    if values.shape != (starts[-1],) or final_values.shape != (n_episodes,):
        raise ValueError(
            f"values {values.shape} / final_values {final_values.shape} do not match "
            f"{starts[-1]} rows in {n_episodes} episodes"
        )
    rows = np.empty(starts[-1], dtype=np.int64)
    for e in range(n_episodes):
        a, b = starts[e], starts[e + 1]
        episode_values = np.append(values[a:b], final_values[e])
        rows[a:b] = a + steering_indices(episode_values, gamma) - 1
    return np.asarray(next_observations, dtype=np.float32)[rows]
