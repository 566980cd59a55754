"""Dataset recipes: ``d2t2 data make RECIPE [--id ID] [--seed N] [--episodes N] [key=value ...]``.

No D4RL download is reachable from the project's machines, so the stochastic tasks get their
own datasets, written in Minari's format (``minari.create_dataset_from_buffers``, hdf5, no jax);
users with a network train on downloaded Minari datasets through the same data layer.
docs/datasets.md describes each recipe and the measured figures of its default dataset.
"""

from __future__ import annotations

from collections.abc import Mapping

from d2t2.collect import frozenlake, gambling, pointmaze, tailgate
from d2t2.collect.common import (
    Recipe,
    check_target,
    parse_params,
    progress_bar,
    validate_dataset_id,
    write_dataset,
)
from d2t2.errors import ConfigError

#: Every recipe, by the name ``d2t2 data make`` takes.
RECIPES: dict[str, Recipe] = {
    "frozenlake": frozenlake.RECIPE,
    "tailgate": tailgate.RECIPE,
    "pointmaze": pointmaze.RECIPE,
    "gambling": gambling.RECIPE,
}


def get_recipe(name: str) -> Recipe:
    try:
        return RECIPES[name]
    except KeyError:
        raise ConfigError(f"unknown recipe {name!r}: choose one of {', '.join(RECIPES)}") from None


def make_dataset(
    recipe: str,
    *,
    dataset_id: str | None = None,
    seed: int = 0,
    episodes: int | None = None,
    overrides: Mapping[str, str] | None = None,
    force: bool = False,
) -> str:
    """Build a local Minari dataset from ``recipe`` and return its id.

    Every input is checked before anything is collected or written: the recipe name, the
    ``key=value`` overrides (against the recipe's typed parameters), optional dependencies, the
    episode count, the seed and the dataset id; an existing dataset is only replaced with
    ``force``. Episodes are reproducible: the same arguments give the same data.
    """
    rec = get_recipe(recipe)
    params = parse_params(rec, dict(overrides or {}))
    rec.check_available()
    n_episodes = rec.default_episodes(params) if episodes is None else int(episodes)
    if n_episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {n_episodes}")
    if int(seed) < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    target_id = validate_dataset_id(
        dataset_id if dataset_id is not None else rec.default_id(params)
    )
    check_target(target_id, force)

    with progress_bar(f"{rec.name} -> {target_id}", n_episodes) as advance:
        collected = rec.collect(params, int(seed), n_episodes, advance)
    record = {
        "recipe": rec.name,
        "params": {k: getattr(params, k) for k in params.__dataclass_fields__},
        "seed": int(seed),
        "episodes": n_episodes,
        **collected.extra,
    }
    write_dataset(target_id, collected, record)
    return target_id


__all__ = ["RECIPES", "get_recipe", "make_dataset"]
