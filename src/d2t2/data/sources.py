"""Loaders: a Minari dataset id or an ``.npz`` of flat per-step arrays (:mod:`d2t2.data.npz`)
-> :class:`Trajectories`.

Every failure a user can fix becomes a :class:`~d2t2.errors.DatasetError` naming the file and
the field. Nothing here writes to disk, except Minari's own download of a remote id (only when
the id is not local and downloads are allowed) and :func:`recover_dataset`, which finishes a
``d2t2 data make`` that was killed while replacing a dataset (docs/datasets.md, "Atomic
writes").
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from d2t2.data.npz import load_npz
from d2t2.data.trajectories import (
    Trajectories,
    build_trajectories,
    check_discrete_size,
    flatten_observation_space,
    flatten_observations,
)
from d2t2.errors import DatasetError, first_line
from d2t2.home import file_lock
from d2t2.memory import over_budget

#: Minari's id grammar: an optional namespace (>= 2 characters, may nest), a name of letters,
#: digits, ``_`` and ``-``, and a version: ``mujoco/hopper/medium-v0``. No dots.
MINARI_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]/)?[-_\w]+?-v\d+$")


def load_trajectories(source: str | os.PathLike[str]) -> Trajectories:
    """Load a Minari id (``d2t2/tailgate-d50-v0``) or an ``.npz`` path into one flat store."""
    text = os.fspath(source)
    if text.endswith(".npz") or Path(text).is_file():
        return load_npz(text)
    # a path (Minari ids never start like one) that is no file: a folder, a device or a FIFO
    if text.startswith(("/", "./", "../", "~")) and Path(text).expanduser().exists():
        raise DatasetError(f"{text}: not a regular file (a folder, a device or a pipe)")
    return load_minari(text)


def check_env_spaces(
    observation_space: gym.Space, action_space: gym.Space, store: Trajectories, env_name: str
) -> None:
    """Refuse, in one line, a dataset whose observations or actions do not fit an environment's
    spaces: the same column layout (keys and widths; Discrete leaves as one-hot), the same kind
    and number of actions, data actions inside a Box's bounds. Call it before training: a
    mismatch otherwise surfaces only when the trained policy is evaluated."""
    where = f"{store.source or 'the dataset'} vs env {env_name}"
    try:
        env_layout, env_dim = flatten_observation_space(observation_space)
    except DatasetError as err:
        raise DatasetError(f"{where}: {err}") from None
    data_layout = {k: tuple(v) for k, v in store.obs_layout.items()}

    def widths(layout: dict) -> dict[str, int]:
        return {k: int(v[1]) - int(v[0]) for k, v in layout.items()}

    if env_dim != store.obs_dim or widths(env_layout) != widths(data_layout):
        raise DatasetError(
            f"{where}: the env's observations are {env_dim} columns {widths(env_layout)}, the "
            f"dataset's {store.obs_dim} {widths(data_layout)}"
        )
    if isinstance(action_space, gym.spaces.Discrete):
        if not store.discrete_actions or int(action_space.n) != store.action_dim:
            kind = "discrete" if store.discrete_actions else "continuous"
            hint = " (an .npz sets it with num_actions)" if store.discrete_actions else ""
            raise DatasetError(
                f"{where}: the env has {action_space}, the dataset {store.action_dim} {kind} "
                f"actions{hint}"
            )
    elif isinstance(action_space, gym.spaces.Box):
        width = int(np.prod(action_space.shape))
        if store.discrete_actions or width != store.action_dim:
            kind = "discrete" if store.discrete_actions else "continuous"
            raise DatasetError(
                f"{where}: the env has actions {action_space}, the dataset {store.action_dim} "
                f"{kind} actions"
            )
        low = np.asarray(action_space.low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)
        tol = 1e-5 * np.maximum(1.0, np.abs(np.where(np.isfinite(high), high, 0)))
        outside = (store.actions < low - tol) | (store.actions > high + tol)
        if outside.any():
            step, col = (int(i) for i in np.argwhere(outside)[0])
            raise DatasetError(
                f"{where}: dataset action {store.actions[step, col]:g} (step {step}, column "
                f"{col}) lies outside the env's bounds [{low[col]:g}, {high[col]:g}]"
            )
    else:
        raise DatasetError(f"{where}: the env's action space {action_space} is not supported")


# --- Minari ----------------------------------------------------------------------------------


def minari_root() -> Path:
    """Where local Minari datasets live (``$MINARI_DATASETS_PATH``, default ~/.minari/datasets)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def check_minari_id(dataset_id: str) -> None:
    if not MINARI_ID.fullmatch(dataset_id):
        raise DatasetError(
            f"{dataset_id!r} is not a Minari dataset id (expected namespace/name-vN, e.g. "
            "'d2t2/frozenlake-4x4-p0.6-v0') nor an existing .npz file"
        )


# --- local datasets: interrupted replaces and completeness ------------------------------------


@dataclass(frozen=True)
class DatasetPaths:
    """Where a local Minari dataset and its replacement live (all in the id's namespace folder,
    hidden, so Minari's listing skips everything but ``path``)."""

    path: Path  # the dataset Minari reads
    old: Path  # the dataset being replaced, between the two renames of a replace
    staging: Path  # a Minari root the new dataset is written under, then renamed onto ``path``
    lock: Path  # :func:`d2t2.home.file_lock` target: one writer or recovery at a time


def dataset_paths(dataset_id: str) -> DatasetPaths:
    check_minari_id(dataset_id)  # the grammar has no dots: the id cannot leave the root
    path = minari_root() / dataset_id
    hidden = path.parent / f".{path.name}.d2t2"
    return DatasetPaths(
        path=path,
        old=hidden.with_name(hidden.name + "-old"),
        staging=hidden.with_name(hidden.name + "-new"),
        lock=hidden.with_name(hidden.name + "-write"),
    )


def finish_replace(paths: DatasetPaths) -> None:
    """Bring a dataset folder back to a whole state after a writer died; call with
    ``paths.lock`` held. A replace renames the dataset to ``old``, the staged one onto ``path``,
    then removes ``old``: if ``path`` is missing the kill came between the renames and the old
    dataset goes back; if both exist only the removal was cut. Staging is always discarded."""
    if paths.old.exists():
        if paths.path.exists():
            shutil.rmtree(paths.old)
        else:
            os.replace(paths.old, paths.path)
    if paths.staging.exists():
        shutil.rmtree(paths.staging)


def recover_dataset(dataset_id: str) -> None:
    """Finish an interrupted ``d2t2 data make`` of this id (see :func:`finish_replace`); a no-op
    that takes no lock and writes nothing when no writer left anything behind."""
    paths = dataset_paths(dataset_id)
    if not (paths.old.exists() or paths.staging.exists()):
        return
    with file_lock(paths.lock):
        finish_replace(paths)


def dataset_complete(dataset_id: str) -> bool:
    """Whether a whole dataset lies at this id: its metadata names it, counts at least one
    episode, and (hdf5) the data file opens with that many episodes. Minari writes
    ``metadata.json`` before the first episode and the count after the last, so a dataset cut
    mid-write (by a writer older than the staged one in :mod:`d2t2.collect`) is not complete."""
    if not MINARI_ID.fullmatch(dataset_id):
        return False
    recover_dataset(dataset_id)
    data = dataset_paths(dataset_id).path / "data"
    try:
        metadata = json.loads((data / "metadata.json").read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(metadata, dict) or metadata.get("dataset_id") != dataset_id:
        return False
    total = metadata.get("total_episodes")
    if not isinstance(total, int) or total < 1:
        return False
    if metadata.get("data_format", "hdf5") != "hdf5":
        return True
    import h5py

    try:
        with h5py.File(data / "main_data.hdf5", "r") as f:
            return len(f.keys()) == total
    except (OSError, KeyError, ValueError):  # missing, truncated or not HDF5
        return False


def _downloads_allowed() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "0") in ("", "0") and os.environ.get(
        "D2T2_OFFLINE", "0"
    ) in ("", "0")


def how_to_get(dataset_id: str) -> str:
    """One line: how to get a dataset that is not here (a recipe's, or Minari's remote ones)."""
    if dataset_id.startswith("d2t2/"):
        return "make it with `d2t2 data make RECIPE` (`d2t2 data make --help` lists them) or set MINARI_DATASETS_PATH"
    return (
        f'get it with `pip install "minari[hf]"` then `minari download {dataset_id}` on a machine '
        "that reaches the dataset host, or set MINARI_DATASETS_PATH to where it is"
    )


def load_minari(dataset_id: str) -> Trajectories:
    check_minari_id(dataset_id)
    import minari

    recover_dataset(dataset_id)
    local_dir = minari_root() / dataset_id
    if not (local_dir / "data" / "metadata.json").is_file():
        _download_minari(dataset_id)
    where = str(local_dir / "data" / "main_data.hdf5")
    _check_declared_hdf5(Path(where))
    try:
        dataset = minari.load_dataset(dataset_id)
        episodes = list(dataset.iterate_episodes())
    except Exception as err:  # h5py raises OSError/KeyError for zero-byte, truncated, non-HDF5
        raise DatasetError(
            f"{where}: cannot read the Minari dataset ({first_line(err)}); the file is empty, "
            "truncated or not HDF5 — regenerate it (`d2t2 data make ... --force`)"
        ) from None

    obs_space, act_space = dataset.observation_space, dataset.action_space
    if not isinstance(act_space, gym.spaces.Discrete | gym.spaces.Box):
        raise DatasetError(f"{where}: action space {act_space} is not supported (Discrete or Box)")
    layout, _ = flatten_observation_space(obs_space)
    if not episodes:
        raise DatasetError(f"{where}: the dataset has no episodes")
    _check_discrete_observations(obs_space, episodes, where)
    env_spec = dataset.spec.env_spec
    metadata = dataset.storage.metadata
    return build_trajectories(
        **_minari_steps(obs_space, episodes, where),
        observation_space=obs_space,
        action_space=act_space,
        obs_layout=layout,
        where=where,
        source=dataset_id,
        env_id=env_spec.id if env_spec is not None else None,
        env_kwargs=dict(env_spec.kwargs) if env_spec is not None else {},
        ref_min_score=_optional_float(metadata.get("ref_min_score")),
        ref_max_score=_optional_float(metadata.get("ref_max_score")),
    )


def _check_declared_hdf5(path: Path) -> None:
    """Refuse, before any array is read, an HDF5 file whose datasets declare more than the
    memory budget (their shapes and types are in the file's headers); one that h5py cannot
    open is left to Minari's own read, which reports it."""
    import h5py  # Minari's storage: imported with it

    declared: dict[str, float] = {}

    def add(name: str, node) -> None:
        if isinstance(node, h5py.Dataset):
            declared[name] = float(node.size) * node.dtype.itemsize
            # a dataset's size counts once, not once per episode shown

    try:
        with h5py.File(path, "r") as f:
            f.visititems(add)
    except (OSError, KeyError, ValueError):
        return
    total = {"its arrays": sum(declared.values())} if declared else {}
    problem = over_budget(total)
    if problem:
        largest = max(declared, key=declared.get)
        raise DatasetError(f"{path}: loading it {problem}; its largest array is {largest!r}")


def _download_minari(dataset_id: str) -> None:
    """Fetch a dataset that is not local, or say in one line why not and how to get it."""
    import minari

    if not _downloads_allowed():
        raise DatasetError(
            f"Minari dataset {dataset_id!r} is not in {minari_root()} and downloads are off; "
            f"{how_to_get(dataset_id)}"
        )
    try:
        minari.download_dataset(dataset_id)
    except Exception as err:  # network, unknown remote id, missing extras: all user-fixable
        raise DatasetError(
            f"Minari dataset {dataset_id!r} is not in {minari_root()} and could not be "
            f"downloaded ({first_line(err)}); {how_to_get(dataset_id)}"
        ) from None


def _minari_steps(obs_space: gym.Space, episodes: list, where: str) -> dict[str, np.ndarray]:
    """Minari's episodes (T+1 observations each) as the flat per-step arrays and episode
    offsets :func:`build_trajectories` takes."""
    obs_rows, next_rows, lengths = [], [], []
    per_step: dict[str, list[np.ndarray]] = {
        name: [] for name in ("actions", "rewards", "terminations", "truncations")
    }
    for episode in episodes:
        obs = flatten_observations(
            obs_space, episode.observations, f"{where}: observations", dtype=None
        )
        steps = len(episode.rewards)
        if steps == 0:
            raise DatasetError(
                f"{where}: episode {episode.id} has length 0; every episode needs a step"
            )
        if obs.shape[0] != steps + 1:
            raise DatasetError(
                f"{where}: episode {episode.id} has {obs.shape[0]} observations for {steps} "
                "steps (Minari stores T+1)"
            )
        obs_rows.append(obs[:-1])
        next_rows.append(obs[1:])
        for name, rows in per_step.items():
            rows.append(_episode_array(episode, name, steps, where))
        lengths.append(steps)
    return {
        "observations": np.concatenate(obs_rows),
        "next_observations": np.concatenate(next_rows),
        **{name: np.concatenate(rows) for name, rows in per_step.items()},
        "episode_starts": np.concatenate(([0], np.cumsum(lengths))),
    }


def _episode_array(episode, name: str, steps: int, where: str) -> np.ndarray:
    """One per-step field of a Minari episode, (steps,) or (steps, width); DatasetError for any
    other shape (a 2-D reward, a dict of actions, a row count that is not the episode's)."""
    arr = np.asarray(getattr(episode, name))
    if arr.dtype.kind not in "biuf" or arr.ndim == 0 or arr.shape[0] != steps:
        raise DatasetError(
            f"{where}: episode {episode.id} field {name!r} has shape {arr.shape} and dtype "
            f"{arr.dtype}; expected {steps} rows of real numbers"
        )
    if name == "actions":
        return arr.reshape(steps, int(np.prod(arr.shape[1:])))
    if arr.shape not in ((steps,), (steps, 1)):
        raise DatasetError(
            f"{where}: episode {episode.id} field {name!r} has shape {arr.shape}; expected "
            f"({steps},), one value per step"
        )
    return arr.reshape(steps)


def _check_discrete_observations(space: gym.Space, episodes: list, where: str) -> None:
    """Discrete observations become one-hot columns: refuse a ``Discrete(n)`` whose n is far
    beyond the values the data hold before allocating (steps x n) floats."""
    leaves: list[tuple[str, tuple[str, ...], gym.spaces.Discrete]] = []

    def visit(sub: gym.Space, keys: tuple[str, ...]) -> None:
        if isinstance(sub, gym.spaces.Dict):
            for key, child in sub.spaces.items():
                visit(child, (*keys, key))
        elif isinstance(sub, gym.spaces.Discrete):
            leaves.append(("/".join(keys) or "observations", keys, sub))

    visit(space, ())
    for name, keys, sub in leaves:
        largest = 0
        for episode in episodes:
            value = episode.observations
            for key in keys:
                value = value.get(key) if isinstance(value, dict) else None
            arr = np.asarray(value) if value is not None else np.zeros(0)
            if arr.size and arr.dtype.kind in "biu":
                largest = max(largest, int(arr.max()) - int(sub.start))
        check_discrete_size(int(sub.n), largest, f"{where}: observation space {name!r} {sub}")


def _optional_float(value) -> float | None:
    return None if value is None else float(value)
