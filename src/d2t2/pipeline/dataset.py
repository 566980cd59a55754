"""The dataset a pipeline trains on: made once by its recipe, loaded, checked against the env,
digested, and served to every stage by one :class:`~d2t2.data.TrajectoryDataModule`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from d2t2.collect import make_dataset
from d2t2.config.schema import DataConfig, EnvConfig, ExperimentConfig
from d2t2.data.datamodule import TrajectoryDataModule
from d2t2.data.sources import check_env_spaces, dataset_complete, load_trajectories, minari_root
from d2t2.data.trajectories import Trajectories
from d2t2.envs.make import make_env_fn
from d2t2.errors import ConfigError
from d2t2.home import arrays_digest, config_hash, file_lock
from d2t2.stages.common import DataFacts, action_bounds


def recipe_dataset_id(data: DataConfig) -> str:
    """The id of a recipe dataset: it hashes (recipe, params, seed, episodes), so changing any
    of them makes a new dataset instead of silently reusing an old one."""
    params = {k: str(v) for k, v in data.recipe_params.items()}
    digest = config_hash(data.recipe, params, data.seed, data.episodes)[:10]
    return f"d2t2/{data.recipe}-{digest}-v0"


def ensure_dataset(data: DataConfig) -> str:
    """The dataset id to train on, making it with its recipe the first time (one process at a
    time: concurrent sweep trials wait for the first)."""
    if data.source:
        return str(data.source)
    dataset_id = recipe_dataset_id(data)
    with file_lock(minari_root() / dataset_id):
        # Minari writes metadata.json before the first episode: only a whole dataset counts.
        if dataset_complete(dataset_id):
            return dataset_id
        make_dataset(
            str(data.recipe),
            dataset_id=dataset_id,
            seed=data.seed,
            episodes=data.episodes,
            overrides=dict(data.recipe_params),
            force=True,
        )
    return dataset_id


def check_env_matches_data(env: EnvConfig, store: Trajectories) -> int | None:
    """Refuse, before any training, an evaluation env that cannot run the policy the data
    trains: another env id than the data's (almost always a config slip, e.g.
    ``data.recipe_params.maze=medium`` without ``env.id``), env kwargs the env refuses, or
    observation / action spaces that do not fit the data's. Returns the env's time limit (None
    when it has none)."""
    if store.env_id and env.id and env.id != store.env_id:
        raise ConfigError(
            f"env.id {env.id!r} is not the dataset's env {store.env_id!r} ({store.source}); "
            f"set env.id={store.env_id}"
        )
    probe = make_env_fn(env.id, dict(env.kwargs), env.max_episode_steps)()
    try:
        check_env_spaces(probe.observation_space, probe.action_space, store, env.id)
        spec = getattr(probe, "spec", None)
        return env.max_episode_steps or (spec.max_episode_steps if spec is not None else None)
    finally:
        probe.close()


def dataset_digest(store: Trajectories) -> str:
    """SHA-256 over the step arrays and episode offsets (16 hex digits)."""
    return arrays_digest(
        store.observations,
        store.next_observations,
        store.actions,
        store.rewards,
        store.terminations,
        store.truncations,
        store.episode_starts,
    )


def labels_digest(store: Trajectories) -> str:
    """Digest of the label columns attached so far (names and values)."""
    names = sorted(store.labels)
    return arrays_digest(
        np.frombuffer(",".join(names).encode(), np.uint8), *(store.labels[n] for n in names)
    )


def make_datamodule(store: Trajectories, cfg: ExperimentConfig):
    data = cfg.data
    return TrajectoryDataModule.from_trajectories(
        store,
        context_length=data.context_length,
        batch_size=data.batch_size,
        val_fraction=data.val_fraction,
        seed=cfg.seed,
        sampling=data.sampling,
        batches_per_epoch=data.batches_per_epoch,
    )


def data_facts(
    store: Trajectories, dm, context_length: int, time_limit: int | None = None
) -> DataFacts:
    """What the data decides about every stage (statistics over the training episodes)."""
    mean, std = dm.observation_stats()
    returns = store.episode_returns()[dm.train_episodes]
    rewards = np.unique(store.rewards)
    bounds = None
    if not store.discrete_actions:
        space = store.action_space
        bounds = action_bounds(space.low, space.high, store.actions[dm.train_steps])
    return DataFacts(
        obs_dim=store.obs_dim,
        action_dim=store.action_dim,
        discrete_actions=store.discrete_actions,
        obs_mean=mean.tolist(),
        obs_std=std.tolist(),
        return_scale=dm.return_scale(),
        context_length=int(context_length),
        max_timestep=int(store.episode_lengths.max()) + 1,
        horizon=int(time_limit or store.episode_lengths.max()),
        return_min=float(returns.min()) if returns.size else 0.0,
        return_max=float(returns.max()) if returns.size else 0.0,
        binary_rewards=bool(rewards.size == 2 and rewards[0] == 0 and rewards[1] > 0),
        action_low=None if bounds is None else bounds[0],
        action_high=None if bounds is None else bounds[1],
    )


@dataclass
class PreparedData:
    """The dataset of a run, as every stage sees it."""

    dataset_id: str
    store: Trajectories  # the dataset as loaded (labels are attached to ``dm``'s copy)
    digest: str
    dm: Any  # the TrajectoryDataModule every stage trains on
    facts: DataFacts


def prepare_data(cfg: ExperimentConfig) -> PreparedData:
    """Make (once) and load the dataset, check it against the env, and build the DataModule."""
    dataset_id = ensure_dataset(cfg.data)
    store = load_trajectories(dataset_id)
    time_limit = check_env_matches_data(cfg.env, store)
    dm = make_datamodule(store, cfg)
    facts = data_facts(store, dm, cfg.data.context_length, time_limit)
    return PreparedData(dataset_id, store, dataset_digest(store), dm, facts)


__all__ = [
    "PreparedData",
    "check_env_matches_data",
    "data_facts",
    "dataset_digest",
    "ensure_dataset",
    "labels_digest",
    "make_datamodule",
    "prepare_data",
    "recipe_dataset_id",
]
