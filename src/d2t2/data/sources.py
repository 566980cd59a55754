"""Loaders: a Minari dataset id or an ``.npz`` of flat per-step arrays -> :class:`Trajectories`.

Every failure a user can fix becomes a :class:`~d2t2.errors.DatasetError` naming the file and
the field. Nothing here writes to disk, except Minari's own download of a remote id (only when
the id is not local and downloads are allowed).
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np

from d2t2.data.trajectories import (
    Trajectories,
    build_trajectories,
    flatten_observation_space,
    flatten_observations,
)
from d2t2.errors import DatasetError

#: Minari's id grammar: an optional namespace (>= 2 characters, may nest), a name of letters,
#: digits, ``_`` and ``-``, and a version: ``mujoco/hopper/medium-v0``. No dots.
MINARI_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]/)?[-_\w]+?-v\d+$")

NPZ_REQUIRED = ("observations", "actions", "rewards", "terminations", "truncations")


def load_trajectories(source: str | os.PathLike[str]) -> Trajectories:
    """Load a Minari id (``d2t2/tailgate-d50-v0``) or an ``.npz`` path into one flat store."""
    text = os.fspath(source)
    if text.endswith(".npz") or Path(text).is_file():
        return load_npz(text)
    return load_minari(text)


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


def _downloads_allowed() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "0") in ("", "0") and os.environ.get(
        "D2T2_OFFLINE", "0"
    ) in ("", "0")


def load_minari(dataset_id: str) -> Trajectories:
    check_minari_id(dataset_id)
    import minari

    local_dir = minari_root() / dataset_id
    if not (local_dir / "data" / "metadata.json").is_file():
        if not _downloads_allowed():
            raise DatasetError(
                f"Minari dataset {dataset_id!r} is not in {minari_root()} and downloads are off; "
                "make one with `d2t2 data make RECIPE` or set MINARI_DATASETS_PATH"
            )
        try:
            minari.download_dataset(dataset_id)
        except Exception as err:  # network, unknown remote id, missing extras: all user-fixable
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise DatasetError(
                f"Minari dataset {dataset_id!r} is not in {minari_root()} and could not be "
                f"downloaded ({reason}); make one with `d2t2 data make RECIPE` or set "
                "MINARI_DATASETS_PATH"
            ) from None
    data_file = local_dir / "data" / "main_data.hdf5"
    where = str(data_file)
    try:
        dataset = minari.load_dataset(dataset_id)
        episodes = list(dataset.iterate_episodes())
    except Exception as err:  # h5py raises OSError/KeyError for zero-byte, truncated, non-HDF5
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DatasetError(
            f"{where}: cannot read the Minari dataset ({reason}); the file is empty, truncated "
            "or not HDF5 — regenerate it (`d2t2 data make ... --force`)"
        ) from None

    obs_space, act_space = dataset.observation_space, dataset.action_space
    layout, _ = flatten_observation_space(obs_space)
    if not episodes:
        raise DatasetError(f"{where}: the dataset has no episodes")
    obs_rows, next_rows, act_rows, rew_rows, term_rows, trunc_rows = [], [], [], [], [], []
    lengths = []
    for episode in episodes:
        obs = flatten_observations(obs_space, episode.observations, f"{where}: observations")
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
        act_rows.append(np.asarray(episode.actions).reshape(steps, -1))
        rew_rows.append(np.asarray(episode.rewards).reshape(steps))
        term_rows.append(np.asarray(episode.terminations).reshape(steps))
        trunc_rows.append(np.asarray(episode.truncations).reshape(steps))
        lengths.append(steps)

    env_spec = dataset.spec.env_spec
    metadata = dataset.storage.metadata
    return build_trajectories(
        observations=np.concatenate(obs_rows),
        next_observations=np.concatenate(next_rows),
        actions=np.concatenate(act_rows),
        rewards=np.concatenate(rew_rows),
        terminations=np.concatenate(term_rows),
        truncations=np.concatenate(trunc_rows),
        episode_starts=np.concatenate(([0], np.cumsum(lengths))),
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


def _optional_float(value) -> float | None:
    return None if value is None else float(value)


# --- .npz ------------------------------------------------------------------------------------


def load_npz(path: str | os.PathLike[str]) -> Trajectories:
    """Flat per-step arrays; episodes end at a termination or truncation.

    Required: ``observations`` (N, d), ``actions`` (N,) int or (N, m) float, ``rewards`` (N,),
    ``terminations`` (N,), ``truncations`` (N,). Optional: ``next_observations`` (N, d) (else
    s_{t+1} is the next row, and an episode's final state repeats its last observation),
    ``num_actions`` (scalar, discrete actions), ``action_low`` / ``action_high`` (continuous
    bounds). A trailing run of steps with no end flag is one truncated episode.
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise DatasetError(f"{where}: no such file")
    if p.stat().st_size == 0:
        raise DatasetError(f"{where}: the file is empty (0 bytes)")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as npz:
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise DatasetError(f"{where}: not an .npz archive (a single .npy array?)")
            for key in npz.files:
                try:
                    arrays[key] = npz[key]
                except ValueError:
                    raise DatasetError(
                        f"{where}: field {key!r} is an object array; refusing to unpickle it "
                        "(store plain numeric arrays)"
                    ) from None
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DatasetError(
            f"{where}: not a readable .npz archive ({reason}); is it truncated or another format?"
        ) from None

    for key in NPZ_REQUIRED:
        if key not in arrays:
            raise DatasetError(
                f"{where}: missing array {key!r} (an .npz needs {', '.join(NPZ_REQUIRED)})"
            )
    for key, arr in arrays.items():
        if arr.dtype.kind in "OSUV":
            raise DatasetError(
                f"{where}: field {key!r} has dtype {arr.dtype}; expected numbers (string and "
                "object arrays are refused)"
            )

    obs = arrays["observations"]
    obs = obs.reshape(obs.shape[0], -1) if obs.ndim != 2 else obs
    n = arrays["rewards"].shape[0] if arrays["rewards"].ndim else 0
    if n == 0:
        raise DatasetError(f"{where}: the dataset has no steps")
    terminations = arrays["terminations"].reshape(-1)
    truncations = arrays["truncations"].reshape(-1).copy()
    if terminations.shape[0] == n and truncations.shape[0] == n:
        ends = (terminations != 0) | (truncations != 0)
        if not ends[-1]:
            truncations[-1] = 1  # an unfinished last episode is cut by the end of the data
            ends[-1] = True
        episode_starts = np.concatenate(([0], np.flatnonzero(ends) + 1))
    else:
        episode_starts = np.array([0, n])  # length mismatch: build_trajectories names it

    if "next_observations" in arrays:
        next_obs = arrays["next_observations"]
        next_obs = next_obs.reshape(next_obs.shape[0], -1) if next_obs.ndim != 2 else next_obs
    elif obs.shape[0] == n:
        next_obs = np.concatenate([obs[1:], obs[-1:]])
        last = episode_starts[1:] - 1
        next_obs[last] = obs[last]
    else:
        next_obs = obs

    actions = arrays["actions"]
    if actions.dtype.kind in "biu":
        num_actions = int(arrays["num_actions"]) if "num_actions" in arrays else None
        if num_actions is None:
            num_actions = int(actions.max()) + 1 if actions.size else 1
        action_space: gym.Space = gym.spaces.Discrete(max(num_actions, 1))
    else:
        width = int(np.prod(actions.shape[1:])) if actions.ndim > 1 else 1
        low = np.broadcast_to(arrays.get("action_low", -np.inf), (width,)).astype(np.float32)
        high = np.broadcast_to(arrays.get("action_high", np.inf), (width,)).astype(np.float32)
        action_space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs.shape[1],), dtype=np.float32)

    return build_trajectories(
        observations=obs,
        next_observations=next_obs,
        actions=actions,
        rewards=arrays["rewards"],
        terminations=terminations,
        truncations=truncations,
        episode_starts=episode_starts,
        observation_space=observation_space,
        action_space=action_space,
        where=where,
        source=where,
    )


def save_npz(trajectories: Trajectories, path: str | os.PathLike[str]) -> None:
    """Write the flat ``.npz`` format that :func:`load_npz` reads (labels are not included)."""
    extra: dict[str, np.ndarray] = {}
    if trajectories.discrete_actions:
        extra["num_actions"] = np.asarray(trajectories.action_dim)
    else:
        extra["action_low"] = trajectories.action_space.low.reshape(-1)
        extra["action_high"] = trajectories.action_space.high.reshape(-1)
    np.savez(
        path,
        observations=trajectories.observations,
        next_observations=trajectories.next_observations,
        actions=trajectories.actions,
        rewards=trajectories.rewards,
        terminations=trajectories.terminations,
        truncations=trajectories.truncations,
        **extra,
    )
