"""The trajectory store, its loaders, window sampling and the DataModule split."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from d2t2.data import gather_transitions, gather_windows, load_trajectories
from d2t2.data.sources import load_npz
from d2t2.data.windows import StepSampler
from tests.factories import make_minari_dataset, random_episode_arrays, write_npz


def store_from_lengths(lengths, **kwargs):
    import tempfile

    arrays = random_episode_arrays(lengths, **kwargs)
    with tempfile.TemporaryDirectory() as tmp:
        return load_npz(write_npz(f"{tmp}/d.npz", **arrays)), arrays


# --- store -----------------------------------------------------------------------------------


def test_store_offsets_returns_and_timesteps_match_a_loop():
    lengths = [3, 1, 5]
    store, arrays = store_from_lengths(lengths)
    assert store.num_episodes == 3 and store.num_steps == 9
    np.testing.assert_array_equal(store.episode_starts, [0, 3, 4, 9])
    np.testing.assert_array_equal(store.timesteps, [0, 1, 2, 0, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(store.episode_index, [0, 0, 0, 1, 2, 2, 2, 2, 2])
    rewards = arrays["rewards"].astype(np.float64)
    expected_rtg, expected_returns = [], []
    for start, length in zip([0, 3, 4], lengths, strict=True):
        episode = rewards[start : start + length]
        expected_returns.append(episode.sum())
        expected_rtg.extend(episode[::-1].cumsum()[::-1])
    np.testing.assert_allclose(store.returns_to_go(), expected_rtg, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(store.episode_returns(), expected_returns, rtol=1e-6)


def test_observation_stats_floor_constant_columns():
    store, _ = store_from_lengths([4, 4])
    mean, std = store.observation_stats()
    np.testing.assert_allclose(mean, store.observations.mean(0), rtol=1e-5, atol=1e-6)
    const = dataclasses.replace(store, observations=np.zeros_like(store.observations))
    assert np.all(const.observation_stats()[1] == 1.0)  # a constant column gets std 1


def test_npz_without_next_observations_uses_the_next_row_within_episodes():
    store, arrays = store_from_lengths([2, 3])
    obs = arrays["observations"]
    np.testing.assert_array_equal(store.next_observations[0], obs[1])
    np.testing.assert_array_equal(store.next_observations[2], obs[3])
    np.testing.assert_array_equal(store.next_observations[1], obs[1])  # last step: repeated


def test_npz_trailing_steps_without_an_end_flag_are_one_truncated_episode(tmp_path):
    arrays = random_episode_arrays([2, 3])
    arrays["truncations"][-1] = False
    arrays["terminations"][-1] = False
    store = load_npz(write_npz(tmp_path / "d.npz", **arrays))
    assert store.num_episodes == 2 and store.truncations[-1]


def test_discrete_actions_get_a_discrete_space(tmp_path):
    arrays = random_episode_arrays([3, 3], discrete=True, num_actions=4)
    store = load_npz(write_npz(tmp_path / "d.npz", **arrays, num_actions=np.asarray(4)))
    assert store.discrete_actions and store.action_dim == 4
    assert store.actions.dtype == np.int64 and store.actions.shape == (6,)


def test_minari_loader_handles_t_plus_one_and_dict_observations():
    dataset = make_minari_dataset("test/dict-v0", [3, 5], dict_obs=True)
    store = load_trajectories("test/dict-v0")
    assert store.num_steps == 8 and store.num_episodes == 2
    assert set(store.obs_layout) == {"observation", "achieved_goal", "desired_goal"}
    assert store.obs_dim == 8
    first = next(dataset.iterate_episodes())
    start, stop = store.obs_layout["desired_goal"]
    np.testing.assert_allclose(
        store.observations[:3, start:stop], first.observations["desired_goal"][:3]
    )
    # the T+1-th observation is the final state of the episode
    np.testing.assert_allclose(
        store.final_observations[0, start:stop], first.observations["desired_goal"][3]
    )
    np.testing.assert_allclose(store.next_observations[:2], store.observations[1:3])


def test_minari_discrete_dataset():
    make_minari_dataset("test/disc-v0", [2, 4], discrete=True)
    store = load_trajectories("test/disc-v0")
    assert store.discrete_actions and store.actions.dtype == np.int64


def test_select_episodes_keeps_labels_aligned():
    store, _ = store_from_lengths([2, 3, 4])
    store = store.with_labels(value=np.arange(9, dtype=np.float32))
    sub = store.select_episodes([2, 0])
    np.testing.assert_array_equal(sub.episode_starts, [0, 4, 6])
    np.testing.assert_array_equal(sub.labels["value"], [5, 6, 7, 8, 0, 1])
    np.testing.assert_array_equal(sub.observations[:4], store.observations[5:9])


# --- windows ---------------------------------------------------------------------------------


def naive_window(store, end, k):
    """One window, one step at a time: the reference the vectorized gather must match."""
    start = store.episode_starts[store.episode_index[end]]
    obs = np.zeros((k, store.obs_dim), np.float32)
    mask = np.zeros(k, bool)
    timesteps = np.zeros(k, np.int64)
    for pos in range(k):
        row = end - (k - 1 - pos)
        if row >= start:
            obs[pos] = store.observations[row]
            mask[pos] = True
            timesteps[pos] = row - start
    return obs, mask, timesteps


def test_windows_pad_on_the_left_and_mask_padding():
    store, _ = store_from_lengths([2, 6])
    batch = gather_windows(store, np.array([0, 1, 7]), context_length=4)
    assert batch["observations"].shape == (3, 4, 3)
    np.testing.assert_array_equal(batch["mask"][0], [False, False, False, True])
    np.testing.assert_array_equal(batch["mask"][1], [False, False, True, True])
    np.testing.assert_array_equal(batch["mask"][2], [True, True, True, True])
    np.testing.assert_array_equal(batch["timesteps"][2], [2, 3, 4, 5])
    np.testing.assert_array_equal(batch["observations"][1, 2:], store.observations[0:2])
    assert not batch["observations"][1, :2].any() and not batch["actions"][1, :2].any()
    np.testing.assert_allclose(batch["returns_to_go"][2, -1], store.returns_to_go()[7])


def test_window_shorter_episode_than_context_never_leaks_the_previous_episode():
    store, _ = store_from_lengths([5, 1, 2])
    batch = gather_windows(store, np.array([5, 7]), context_length=6)
    assert batch["mask"][0].sum() == 1 and batch["mask"][1].sum() == 2
    np.testing.assert_array_equal(batch["observations"][0, -1], store.observations[5])
    assert not batch["observations"][0, :-1].any()


def test_windows_carry_label_columns():
    store, _ = store_from_lengths([3, 3])
    store = store.with_labels(
        value=np.arange(6, dtype=np.float32), guidance_target=np.ones((6, 3), np.float32)
    )
    batch = gather_windows(store, np.array([4]), context_length=3)
    np.testing.assert_array_equal(batch["value"][0], [0, 3, 4])
    assert batch["guidance_target"].shape == (1, 3, 3)
    assert not batch["guidance_target"][0, 0].any()


def test_transitions_exclude_truncation_from_terminals():
    store, arrays = store_from_lengths([2, 2])  # episode 0 terminates, episode 1 truncates
    batch = gather_transitions(store, np.arange(4))
    np.testing.assert_array_equal(batch["terminals"], [0, 1, 0, 0])
    np.testing.assert_array_equal(batch["next_observations"][0], arrays["observations"][1])


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=8),
    k=st.integers(1, 9),
    seed=st.integers(0, 2**16),
)
def test_vectorized_windows_equal_the_naive_loop(lengths, k, seed):
    store, _ = store_from_lengths(lengths, seed=seed)
    ends = np.random.default_rng(seed).integers(0, store.num_steps, size=7)
    batch = gather_windows(store, ends, k)
    for b, end in enumerate(ends):
        obs, mask, timesteps = naive_window(store, int(end), k)
        np.testing.assert_array_equal(batch["observations"][b], obs)
        np.testing.assert_array_equal(batch["mask"][b], mask)
        np.testing.assert_array_equal(batch["timesteps"][b], timesteps)
        assert batch["mask"][b, -1]  # the sampled step is always the last position


@settings(max_examples=30, deadline=None)
@given(lengths=st.lists(st.integers(1, 30), min_size=2, max_size=10), seed=st.integers(0, 99))
def test_episode_sampling_is_uniform_over_episodes(lengths, seed):
    store, _ = store_from_lengths(lengths)
    sampler = StepSampler(
        store, np.arange(store.num_steps), 4000, 1, seed=seed, sampling="episodes"
    )
    picks = next(iter(sampler))
    counts = np.bincount(store.episode_index[picks], minlength=store.num_episodes) / picks.size
    assert np.all(np.abs(counts - 1 / store.num_episodes) < 0.05)


def test_step_sampler_is_reproducible_and_changes_per_epoch():
    store, _ = store_from_lengths([10, 10])
    steps = np.arange(store.num_steps)
    a = StepSampler(store, steps, 8, 2, seed=3)
    b = StepSampler(store, steps, 8, 2, seed=3)
    first_a, first_b = list(a), list(b)
    np.testing.assert_array_equal(np.stack(first_a), np.stack(first_b))
    assert not np.array_equal(np.stack(list(a)), np.stack(first_a))  # epoch 1 differs


# --- DataModule ------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 6), min_size=1, max_size=15),
    val_fraction=st.sampled_from([0.0, 0.1, 0.3, 0.5]),
    seed=st.integers(0, 1000),
)
def test_split_puts_each_episode_on_exactly_one_side(lengths, val_fraction, seed):
    from d2t2.data.datamodule import TrajectoryDataModule

    store, _ = store_from_lengths(lengths)
    dm = TrajectoryDataModule.from_trajectories(store, val_fraction=val_fraction, seed=seed)
    train, val = set(dm.train_episodes.tolist()), set(dm.val_episodes.tolist())
    assert not train & val and train | val == set(range(store.num_episodes))
    assert train  # always something to train on
    steps = np.concatenate([dm.train_steps, dm.val_steps])
    assert sorted(steps.tolist()) == list(range(store.num_steps))
    again = TrajectoryDataModule.from_trajectories(store, val_fraction=val_fraction, seed=seed)
    np.testing.assert_array_equal(again.val_episodes, dm.val_episodes)


def test_datamodule_serves_the_view_the_module_declares():
    import torch

    from d2t2.data.datamodule import TrajectoryDataModule

    store, _ = store_from_lengths([5, 5, 5, 5])
    dm = TrajectoryDataModule.from_trajectories(
        store, context_length=3, batch_size=4, batches_per_epoch=2, val_fraction=0.25
    )

    class FakeTrainer:
        def __init__(self, view):
            self.lightning_module = type("M", (), {"data_view": view})()

    dm.trainer = FakeTrainer("windows")
    windows = next(iter(dm.train_dataloader()))
    assert windows["observations"].shape == (4, 3, 3) and windows["mask"].dtype == torch.bool
    train_episodes = set(dm.train_episodes.tolist())
    assert len(dm.train_dataloader()) == 2
    dm.trainer = FakeTrainer("transitions")
    transitions = next(iter(dm.train_dataloader()))
    assert transitions["observations"].shape == (4, 3) and "terminals" in transitions
    val = list(dm.val_dataloader())
    assert sum(len(b["rewards"]) for b in val) == 5  # one held-out episode of 5 steps
    assert not set(store.episode_index[dm.val_steps].tolist()) & train_episodes


def test_datamodule_loads_label_columns_from_npz(tmp_path):
    from d2t2.data.datamodule import TrajectoryDataModule

    arrays = random_episode_arrays([4, 4])
    path = write_npz(tmp_path / "d.npz", **arrays)
    labels = write_npz(tmp_path / "labels.npz", value=np.arange(8, dtype=np.float32))
    dm = TrajectoryDataModule(path, labels=labels)
    dm.setup("fit")
    np.testing.assert_array_equal(dm.trajectories.labels["value"], np.arange(8))
    mean, std = dm.observation_stats()
    assert mean.shape == (3,) and std.shape == (3,)
    assert dm.return_scale() > 0
