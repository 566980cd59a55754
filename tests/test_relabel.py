"""Steering-guidance relabelling (eq. 4) against brute force."""

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from d2t2.data.relabel import guidance_targets, steering_indices


def brute_force(values, gamma):
    """Direct eq. 4 in exact rational arithmetic is overkill: with gamma a power of two and
    small integer values every product below is exact in float64."""
    T = len(values) - 1
    out = []
    for t in range(T):
        scores = [gamma ** (j - t) * values[j] for j in range(t + 1, T + 1)]
        out.append(t + 1 + int(np.argmax(scores)))  # argmax returns the first maximiser
    return np.array(out, dtype=np.int64)


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(st.integers(-8, 8), min_size=2, max_size=40),
    gamma=st.sampled_from([1.0, 0.5, 0.25]),
)
def test_matches_brute_force_exactly_with_ties_and_negatives(values, gamma):
    # Dyadic gamma and small integers: every score is exact, so ties are real ties.
    values = [float(v) for v in values]
    np.testing.assert_array_equal(
        steering_indices(np.array(values), gamma), brute_force(values, gamma)
    )


@settings(max_examples=200, deadline=None)
@given(
    # No subnormals: training tests in the same process flush denormals (torch.set_flush_denormal),
    # and hypothesis refuses to generate them then.
    values=st.lists(
        st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=False), min_size=2, max_size=60
    ),
    gamma=st.floats(0.05, 1.0, allow_subnormal=False),
)
def test_picks_a_maximiser_for_any_gamma(values, gamma):
    v = np.array(values)
    idx = steering_indices(v, gamma)
    T = len(v) - 1
    for t in range(T):
        j = np.arange(t + 1, T + 1)
        scores = gamma ** (j - t) * v[j]
        chosen = gamma ** (idx[t] - t) * v[idx[t]]
        assert t < idx[t] <= T
        assert chosen >= scores.max() - 1e-9 * max(1.0, abs(scores.max()))


def test_single_step_episode_maps_to_final_state():
    np.testing.assert_array_equal(steering_indices(np.array([5.0, -3.0]), 0.9), [1])


def test_equal_future_values_prefer_the_earliest():
    np.testing.assert_array_equal(steering_indices(np.array([0.0, 2.0, 2.0, 2.0]), 0.9), [1, 2, 3])


def test_long_episode_no_underflow():
    """T = 100000, gamma = 0.7: gamma^T underflows, the relative comparisons must not."""
    T = 100_000
    start = time.perf_counter()
    # Negative values: the furthest state is always best (its discount shrinks the penalty).
    idx = steering_indices(-np.ones(T + 1), 0.7)
    np.testing.assert_array_equal(idx, np.full(T, T))
    # Zeros with one positive value at the very end: a tiny positive score beats zero even
    # when gamma^(T-t) is far below the smallest float.
    values = np.zeros(T + 1)
    values[-1] = 1.0
    np.testing.assert_array_equal(steering_indices(values, 0.7), np.full(T, T))
    # One negative value at the end, zeros before: zero (earliest) beats a negative score.
    values[-1] = -1.0
    np.testing.assert_array_equal(steering_indices(values, 0.7)[:-1], np.arange(1, T))
    assert time.perf_counter() - start < 3.0


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        steering_indices(np.array([1.0]), 0.9)
    with pytest.raises(ValueError):
        steering_indices(np.array([1.0, np.nan]), 0.9)
    with pytest.raises(ValueError):
        steering_indices(np.array([1.0, 2.0]), 0.0)


def test_guidance_targets_use_next_observations_and_final_state():
    # Two episodes: lengths 3 and 1. Observation of row i is [i]; next_observation is [i + 0.5]
    # stands for s_{t+1} (the final observation at each episode's last row).
    obs = np.arange(4, dtype=np.float32)[:, None]
    next_obs = obs + 0.5
    starts = np.array([0, 3, 4])
    values = np.array([0.0, 5.0, 1.0, 7.0])  # V(s_t) per row
    final_values = np.array([2.0, 0.0])  # V(s_T) per episode
    g = guidance_targets(values, final_values, next_obs, starts, gamma=1.0)
    # Episode 0: V = [0, 5, 1, 2] -> j* = [1, 3, 3] -> s_1 = next_obs[0], s_3 = next_obs[2].
    np.testing.assert_array_equal(g[:, 0], [0.5, 2.5, 2.5, 3.5])
    assert g.dtype == np.float32 and g.shape == (4, 1)
