"""Plumbing shared by every dataset recipe: typed parameters, dataset ids, rollouts, a progress
bar, and an all-or-nothing Minari writer.

A recipe (one module per task) only describes its parameters, its behaviour policy and its
reference scores; everything that touches user input or the disk lives here, so each check is
written once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import sys
import time
import typing
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from d2t2 import __version__

# Minari's id grammar, ``(namespace/)name-vN``, with the version made mandatory: an id without
# one would be stored under a name ``minari.load_dataset`` then resolves differently. One
# grammar for the loaders and the recipes.
from d2t2.data.sources import MINARI_ID as DATASET_ID_RE
from d2t2.data.sources import (
    dataset_complete,
    dataset_paths,
    finish_replace,
    minari_root,
    recover_dataset,
)
from d2t2.envs.outcomes import outcome_rates
from d2t2.errors import ConfigError, DatasetError
from d2t2.home import atomic_write_text, file_lock

# minari and rich are imported inside the functions that use them: importing a recipe stays light.

Policy = Callable[[Any, int], Any]
"""``policy(observation, t) -> action``; t is the step index within the episode."""


# --- recipes --------------------------------------------------------------------------------


@dataclass
class Collected:
    """What a recipe's ``collect`` returns: the episodes and everything the metadata needs."""

    episodes: list[Any]  # minari.data_collector.EpisodeBuffer
    env: gym.Env  # made with gym.make, so env.spec records the id and kwargs
    ref_min_score: float
    ref_max_score: float
    algorithm_name: str
    description: str
    requirements: list[str] | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # recipe-specific measured figures


@dataclass(frozen=True)
class Recipe:
    """A named way of generating a dataset.

    ``params`` is a frozen dataclass whose fields are the ``key=value`` overrides (types: bool,
    int, float, str or ``Literal``); it may define ``problems() -> dict[key, reason]`` for range
    checks. ``collect(params, seed, episodes, advance)`` must call ``advance()`` once per episode.
    ``check_available()`` raises :class:`ConfigError` when an optional dependency is missing.
    ``smoke_params``: what ``--smoke`` shrinks besides the episode count (e.g. Monte Carlo
    reference estimates, which cost a smoke run more than all its training).
    """

    name: str
    summary: str
    params: type
    default_episodes: Callable[[Any], int]
    default_id: Callable[[Any], str]
    collect: Callable[[Any, int, int, Callable[[], None]], Collected]
    check_available: Callable[[], None] = lambda: None
    smoke_params: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def valid_keys(params_cls: type) -> str:
    return ", ".join(f.name for f in dataclasses.fields(params_cls))


def parse_params(recipe: Recipe, overrides: Mapping[str, Any]) -> Any:
    """Overrides (strings from a command line, or values already parsed by
    :func:`d2t2.config.parse_overrides`) -> the recipe's typed parameters; any problem is one
    ConfigError line."""
    cls = recipe.params
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in names:
            raise ConfigError(
                f"recipe {recipe.name!r} has no parameter {key!r} (valid keys: {valid_keys(cls)})"
            )
        try:
            values[key] = _convert(hints[key], raw)
        except ValueError as err:
            raise ConfigError(
                f"recipe {recipe.name!r}: {key}={raw!r}: {err} (valid keys: {valid_keys(cls)})"
            ) from None
    params = cls(**values)
    problems: dict[str, str] = params.problems() if hasattr(params, "problems") else {}
    for key, reason in problems.items():
        raise ConfigError(
            f"recipe {recipe.name!r}: {key}={getattr(params, key)!r}: {reason} "
            f"(valid keys: {valid_keys(cls)})"
        )
    return params


def _convert(kind: Any, raw: Any) -> Any:
    args = typing.get_args(kind)
    if type(None) in args and len(args) == 2:  # ``X | None``: "none" (or "") leaves it unset
        if raw is None or (isinstance(raw, str) and raw.strip().lower() in {"", "none", "null"}):
            return None
        return _convert(next(a for a in args if a is not type(None)), raw)
    if not isinstance(raw, str):
        # already parsed (a YAML config or parse_overrides): accept the right type, and an
        # integer where a float is expected
        ok = isinstance(raw, kind) if kind in (bool, int, float, str) else False
        if kind is float and isinstance(raw, int) and not isinstance(raw, bool):
            raw, ok = float(raw), True
        if kind is int and isinstance(raw, bool):
            ok = False
        if not ok:
            raw = str(raw)
        elif kind is float and not np.isfinite(raw):
            raise ValueError("must be a finite number")
        else:
            return raw
    if typing.get_origin(kind) is Literal:
        choices = typing.get_args(kind)
        if raw not in choices:
            raise ValueError(f"must be one of {', '.join(map(str, choices))}")
        return raw
    if kind is bool:
        lowered = raw.lower()
        if lowered in {"1", "true", "yes", "on"}:
            return True
        if lowered in {"0", "false", "no", "off"}:
            return False
        raise ValueError("must be true or false")
    if kind is int:
        try:
            return int(raw)
        except ValueError:
            raise ValueError("must be an integer") from None
    if kind is float:
        try:
            value = float(raw)
        except ValueError:
            raise ValueError("must be a number") from None
        if not np.isfinite(value):
            raise ValueError("must be a finite number")
        return value
    if kind is str:
        if not raw:
            raise ValueError("must not be empty")
        return raw
    raise TypeError(f"unsupported parameter type {kind!r}")  # a recipe bug, not user input


# --- dataset ids ----------------------------------------------------------------------------


def id_part(value: Any) -> str:
    """A parameter value as an id fragment: ``0.6 -> "0_6"``, ``50.0 -> "50"``, ``True -> "1"``.

    Minari names allow only ``[-_A-Za-z0-9]``, so a dot cannot appear (``p0.6`` is not a valid
    id, hence ``p0_6``).
    """
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        text = f"{value:g}" if value != int(value) else str(int(value))
    else:
        text = str(value)
    text = text.replace(".", "_").replace("-", "m").replace("+", "")
    return re.sub(r"[^\w]", "", text)


def short_hash(text: str) -> str:
    return hashlib.sha1(text.encode()).hexdigest()[:6]


def default_dataset_id(stem: str, params: Any, in_stem: tuple[str, ...] = ()) -> str:
    """``d2t2/<stem>[-<key><value> for each non-default key not already in the stem]-v0``.

    The stem carries the parameters that name the dataset (``frozenlake-4x4-p0_6``); any other
    parameter the user changed is appended, so two different recipes never share a default id.
    """
    parts = [stem]
    for f in dataclasses.fields(params):
        if f.name in in_stem:
            continue
        value = getattr(params, f.name)
        if value != f.default:
            parts.append(f"{f.name}{id_part(value)}")
    return f"d2t2/{'-'.join(parts)}-v0"


def validate_dataset_id(dataset_id: str) -> str:
    """Reject an id Minari cannot list or load, before anything is written."""
    if not isinstance(dataset_id, str) or not DATASET_ID_RE.fullmatch(dataset_id):
        raise ConfigError(
            f"invalid dataset id {dataset_id!r}: use (namespace/)name-vN with letters, digits, "
            "'_' and '-' only, e.g. d2t2/frozenlake-4x4-p0_6-v0"
        )
    return dataset_id


def dataset_path(dataset_id: str) -> Path:
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path(dataset_id))


def check_target(dataset_id: str, force: bool) -> Path:
    """The directory the dataset will occupy; ConfigError if it is taken and ``force`` is off,
    or if it would nest a dataset inside another one or replace a whole namespace."""
    from minari.storage.datasets_root_dir import get_dataset_path

    root = Path(get_dataset_path())
    path = dataset_path(dataset_id)
    recover_dataset(dataset_id)  # an interrupted replace counts as the dataset it restores
    for parent in path.relative_to(root).parents:
        if parent != Path(".") and (root / parent / "data").exists():
            raise ConfigError(f"dataset id {dataset_id!r} would nest inside dataset {parent}")
    if path.exists():
        if not (path / "data").exists():
            raise ConfigError(
                f"{dataset_id!r} is an existing namespace directory ({path}), not a dataset; "
                "choose another id"
            )
        if not force:
            raise ConfigError(
                f"dataset {dataset_id!r} already exists at {path}; pass --force to replace it"
            )
    return path


# --- rollouts -------------------------------------------------------------------------------


def _stack(items: list[Any]) -> Any:
    if isinstance(items[0], dict):
        return {k: _stack([it[k] for it in items]) for k in items[0]}
    return np.stack([np.asarray(it) for it in items])


def rollout(
    env: gym.Env,
    policy: Policy,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
) -> tuple[Any, list[dict[str, Any]]]:
    """Run one episode; returns a Minari ``EpisodeBuffer`` (T+1 observations) and the infos.

    Reproducibility: pass ``seed`` on the first episode only; later resets continue the env's
    RNG, so a whole dataset is fixed by one seed.
    """
    from minari.data_collector import EpisodeBuffer

    obs, info = env.reset(seed=seed, options=options)
    observations, actions, rewards, terms, truncs, infos = [obs], [], [], [], [], [info]
    t = 0
    while True:
        action = policy(obs, t)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        infos.append(info)
        t += 1
        if terminated or truncated:
            break
    buffer = EpisodeBuffer(
        seed=seed,
        observations=_stack(observations),
        actions=_stack(actions),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terms, dtype=bool),
        truncations=np.asarray(truncs, dtype=bool),
    )
    return buffer, infos


def mean_return(
    env: gym.Env, policy_for_episode: Callable[[int], Policy], episodes: int, seed: int
) -> float:
    """Monte Carlo mean return (reference scores); ``policy_for_episode(e)`` gives episode e's
    policy, so per-episode randomness (a driver's headway) is drawn by the caller."""
    total = 0.0
    for e in range(episodes):
        buffer, _ = rollout(env, policy_for_episode(e), seed=seed if e == 0 else None)
        total += float(np.sum(buffer.rewards))
    return total / max(episodes, 1)


def episode_stats(env_id: str, episodes: list[Any]) -> dict[str, float]:
    """Behaviour figures written into a dataset's description and metadata."""
    returns = np.array([float(np.sum(ep.rewards)) for ep in episodes])
    lengths = np.array([len(ep.rewards) for ep in episodes])
    stats = {
        "episodes": float(len(episodes)),
        "steps": float(lengths.sum()),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "length_mean": float(lengths.mean()),
    }
    stats.update(
        outcome_rates(
            env_id,
            [np.asarray(ep.rewards) for ep in episodes],
            np.array([bool(ep.terminations[-1]) for ep in episodes]),
        )
    )
    return stats


def describe_stats(stats: Mapping[str, float]) -> str:
    text = (
        f"Behaviour: {int(stats['episodes'])} episodes, {int(stats['steps'])} steps, return "
        f"{stats['return_mean']:.4g} +- {stats['return_std']:.3g} "
        f"(min {stats['return_min']:.4g}, max {stats['return_max']:.4g})"
    )
    for key in ("success_rate", "crash_rate"):
        if key in stats:
            text += f", {key.replace('_', ' ')} {100 * stats[key]:.2f}%"
    return text + "."


# --- progress -------------------------------------------------------------------------------


@contextmanager
def progress_bar(description: str, total: int) -> Iterator[Callable[[], None]]:
    """A rich progress bar on stderr (stdout stays clean for the dataset id); yields ``advance``."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
        disable=not console.is_terminal,
    ) as progress:
        task = progress.add_task(description, total=total)
        yield lambda: progress.advance(task)


# --- writing --------------------------------------------------------------------------------

_MINARI_ADVICE = (
    r"`code_permalink` is set to None|`author_email` is set to None|`eval_env` is set to None"
)


def write_dataset(dataset_id: str, collected: Collected, recipe_record: dict[str, Any]) -> None:
    """Write ``collected`` as a local Minari hdf5 dataset at ``dataset_id``, all or nothing.

    Minari writes into a hidden staging root beside the dataset
    (:class:`~d2t2.data.sources.DatasetPaths`); only the finished dataset is renamed onto the
    id, after a dataset being replaced (``--force``) is renamed aside, and the old one is
    removed last. Killed at any point (even ``kill -9``), the id holds the old dataset or the new
    one, or holds nothing for the instant between the two renames, when the old one waits
    aside and the next reader of the id puts it back (:func:`~d2t2.data.sources.finish_replace`).
    A failure or Ctrl-C restores the old dataset at once.
    """
    import minari
    from minari.namespace import NAMESPACE_METADATA_FILENAME

    paths = dataset_paths(dataset_id)
    with file_lock(paths.lock):
        finish_replace(paths)  # a writer killed before us left its state behind
        try:
            with _minari_root(paths.staging), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=_MINARI_ADVICE, category=UserWarning)
                dataset = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=_paced(collected.episodes),
                    env=collected.env,
                    algorithm_name=collected.algorithm_name,
                    author="d2t2",
                    code_permalink=f"d2t2 {__version__}, d2t2.collect ({recipe_record['recipe']})",
                    ref_min_score=float(collected.ref_min_score),
                    ref_max_score=float(collected.ref_max_score),
                    description=collected.description,
                    data_format="hdf5",
                    requirements=collected.requirements,
                )
                dataset.storage.update_metadata(
                    {"d2t2_recipe": json.dumps(recipe_record, sort_keys=True)}
                )
            staged = paths.staging / dataset_id
            _sync_tree(staged)
            _test_pause("staged")
            namespace = dataset_id.rpartition("/")[0]
            if namespace:  # Minari lists a namespace only if it has its metadata file
                ns_file = Path(namespace) / NAMESPACE_METADATA_FILENAME
                if not (minari_root() / ns_file).exists():
                    atomic_write_text(
                        minari_root() / ns_file, (paths.staging / ns_file).read_text()
                    )
            paths.path.parent.mkdir(parents=True, exist_ok=True)
            if paths.path.exists():
                os.replace(paths.path, paths.old)
                _test_pause("aside")
            os.replace(staged, paths.path)
            _sync_dir(paths.path.parent)
            _test_pause("swapped")
            finish_replace(paths)  # drops the old dataset and the staging root
        except BaseException as err:
            finish_replace(paths)  # the old dataset back if it was moved aside; staging gone
            if isinstance(err, OSError):
                raise DatasetError(
                    f"could not write dataset {dataset_id!r} at {paths.path}: {err}"
                ) from err
            raise


@contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at another datasets root for the block (Minari reads the variable on each
    call and offers no other way to write a dataset elsewhere than under its id)."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _sync_tree(root: Path) -> None:
    """fsync every file and folder under ``root``: the rename that publishes the dataset must
    not reach the disk before its contents do (a power cut, not only a killed process)."""
    for folder, _, files in os.walk(root):
        for name in files:
            fd = os.open(os.path.join(folder, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _sync_dir(Path(folder))


def _sync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


#: Test hook: ``D2T2_TEST_DATASET_PAUSE=<point>`` makes the writer announce the point on stderr
#: and sleep there, so tests can kill it at a known moment. Points: ``episodes`` (one episode
#: written, Minari's file open), ``staged``, ``aside`` (old dataset renamed away, new one not
#: yet in place), ``swapped`` (new one in place, old one not yet removed).
TEST_PAUSE_ENV = "D2T2_TEST_DATASET_PAUSE"


def _test_pause(point: str) -> None:
    if os.environ.get(TEST_PAUSE_ENV) == point:
        print(f"d2t2-test: paused at {point}", file=sys.stderr, flush=True)
        time.sleep(600)


def _paced(episodes: list[Any]) -> Iterable[Any]:
    if os.environ.get(TEST_PAUSE_ENV) != "episodes":
        return episodes

    def paced() -> Iterator[Any]:
        for i, episode in enumerate(episodes):
            if i == 1:
                _test_pause("episodes")
            yield episode

    return paced()


__all__ = [
    "Collected",
    "DATASET_ID_RE",
    "Policy",
    "Recipe",
    "check_target",
    "dataset_complete",
    "default_dataset_id",
    "describe_stats",
    "episode_stats",
    "id_part",
    "mean_return",
    "parse_params",
    "progress_bar",
    "rollout",
    "short_hash",
    "validate_dataset_id",
    "write_dataset",
]
