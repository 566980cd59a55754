"""The ``.npz`` format (docs/datasets.md): flat per-step arrays in one archive ->
:class:`~d2t2.data.Trajectories`, and back. Every member's size is checked against the memory
budget from its ``.npy`` header before anything is decompressed (:mod:`d2t2.memory`)."""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import gymnasium as gym
import numpy as np

from d2t2.data.trajectories import Trajectories, build_trajectories, check_discrete_size
from d2t2.errors import DatasetError, first_line
from d2t2.memory import over_budget

NPZ_REQUIRED = ("observations", "actions", "rewards", "terminations", "truncations")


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
    arrays = _read_npz(p, where)
    _check_npz_fields(arrays, where)
    obs = _as_rows(arrays["observations"])
    n = arrays["rewards"].shape[0]
    if n == 0:
        raise DatasetError(f"{where}: the dataset has no steps")
    terminations, truncations, episode_starts = _npz_episodes(arrays, n, where)
    if "next_observations" in arrays:
        next_obs = _as_rows(arrays["next_observations"])
    elif obs.shape[0] == n:
        next_obs = np.concatenate([obs[1:], obs[-1:]])
        last = episode_starts[1:] - 1
        next_obs[last] = obs[last]
    else:
        next_obs = obs
    action_space = _npz_action_space(arrays, where)
    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs.shape[1],), dtype=np.float32)

    return build_trajectories(
        observations=obs,
        next_observations=next_obs,
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminations=terminations,
        truncations=truncations,
        episode_starts=episode_starts,
        observation_space=observation_space,
        action_space=action_space,
        where=where,
        source=where,
    )


def _check_npz_fields(arrays: dict[str, np.ndarray], where: str) -> None:
    """Every required array is there, every array numeric, every per-step one not a scalar."""
    for key in NPZ_REQUIRED:
        if key not in arrays:
            raise DatasetError(
                f"{where}: missing array {key!r} (an .npz needs {', '.join(NPZ_REQUIRED)})"
            )
    for key, arr in arrays.items():
        if arr.dtype.kind not in "biuf":
            raise DatasetError(
                f"{where}: field {key!r} has dtype {arr.dtype}; expected real numbers (string, "
                "object and complex arrays are refused)"
            )
    for key in (*NPZ_REQUIRED, "next_observations"):
        if key in arrays and arrays[key].ndim == 0:
            raise DatasetError(
                f"{where}: field {key!r} is a scalar; expected one row per step (N, ...)"
            )


def _as_rows(arr: np.ndarray) -> np.ndarray:
    """(N, ...) observations as (N, d)."""
    return arr.reshape(arr.shape[0], -1) if arr.ndim != 2 else arr


def _npz_episodes(
    arrays: dict[str, np.ndarray], n: int, where: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``terminations``, ``truncations`` (the last step flagged truncated if no flag ends the
    data) and the episode offsets their flags give."""
    for key in ("rewards", "terminations", "truncations"):
        if arrays[key].shape[1:] not in ((), (1,)):  # before reshape(-1) hides a 2nd column
            raise DatasetError(
                f"{where}: field {key!r} has shape {arrays[key].shape}; expected (N,), one "
                "value per step"
            )
    terminations = arrays["terminations"].reshape(-1)
    truncations = arrays["truncations"].reshape(-1).copy()
    if terminations.shape[0] != n or truncations.shape[0] != n:
        # a length mismatch: build_trajectories names it
        return terminations, truncations, np.array([0, n])
    ends = (terminations != 0) | (truncations != 0)
    if not ends[-1]:
        truncations[-1] = 1  # an unfinished last episode is cut by the end of the data
        ends[-1] = True
    return terminations, truncations, np.concatenate(([0], np.flatnonzero(ends) + 1))


def _npz_action_space(arrays: dict[str, np.ndarray], where: str) -> gym.Space:
    """Discrete for integer actions (``num_actions``, else the largest action + 1), else a Box
    within ``action_low`` / ``action_high``; a field of the other kind of space is refused."""
    actions = arrays["actions"]
    if actions.dtype.kind in "biu":
        for key in ("action_low", "action_high"):
            if key in arrays:
                raise DatasetError(
                    f"{where}: field {key!r} is given but 'actions' are integers (a discrete "
                    "space); store float actions for a continuous space, or drop the bounds"
                )
        largest = int(actions.max()) if actions.size else 0
        if largest >= np.iinfo(np.int64).max:
            raise DatasetError(
                f"{where}: field 'actions' holds {largest}, beyond a 64-bit action index; "
                "discrete actions are 0..n-1"
            )
        if "num_actions" in arrays:
            num_actions = _num_actions(arrays["num_actions"], largest, where)
        else:
            num_actions = largest + 1
        return gym.spaces.Discrete(max(num_actions, 1))
    if "num_actions" in arrays:
        raise DatasetError(
            f"{where}: field 'num_actions' is given but 'actions' are floats (a continuous "
            "space); store integer actions for a discrete space, or drop num_actions"
        )
    width = int(np.prod(actions.shape[1:])) if actions.ndim > 1 else 1
    low = _action_bound(arrays, "action_low", -np.inf, width, where)
    high = _action_bound(arrays, "action_high", np.inf, width, where)
    if (low > high).any():
        col = int(np.flatnonzero(low > high)[0])
        raise DatasetError(
            f"{where}: field 'action_low' is above 'action_high' at column {col} "
            f"({low[col]} > {high[col]})"
        )
    return gym.spaces.Box(low=low, high=high, dtype=np.float32)


def _read_npz(p: Path, where: str) -> dict[str, np.ndarray]:
    """Every member of the archive as an array; one DatasetError line for anything else."""
    if not p.is_file():
        what = (
            "no such file"
            if not p.exists()
            else "not a regular file (a folder, a device or a pipe)"
        )
        raise DatasetError(f"{where}: {what}")
    if p.stat().st_size == 0:
        raise DatasetError(f"{where}: the file is empty (0 bytes)")
    try:
        loaded = np.load(p, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise DatasetError(
            f"{where}: not a readable .npz archive ({first_line(err)}); is it truncated or "
            "another format?"
        ) from None
    if isinstance(loaded, np.ndarray):  # np.load reads a .npy file whatever its name
        raise DatasetError(
            f"{where}: a single .npy array (shape {loaded.shape}), not an .npz archive of named "
            "arrays; save one with np.savez(path, observations=..., actions=..., ...)"
        )
    arrays: dict[str, np.ndarray] = {}
    with loaded as npz:
        _check_declared_sizes(npz, where)
        for key in npz.files:
            try:
                value = npz[key]
            except ValueError as err:
                if "allow_pickle" in str(err):
                    raise DatasetError(
                        f"{where}: field {key!r} is an object array; refusing to unpickle it "
                        "(store plain numeric arrays)"
                    ) from None
                raise DatasetError(
                    f"{where}: field {key!r} is not a readable .npy array ({first_line(err)})"
                ) from None
            except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as err:
                raise DatasetError(
                    f"{where}: field {key!r} cannot be read ({first_line(err)}); is the archive "
                    "truncated or corrupt?"
                ) from None
            # NpzFile hands back the raw bytes of a member that is not a .npy array.
            if not isinstance(value, np.ndarray):
                raise DatasetError(
                    f"{where}: member {key!r} of the archive is not a .npy array; an .npz holds "
                    "only arrays saved by np.savez"
                )
            arrays[key] = value
    return arrays


def _declared_bytes(npz, key: str) -> int:
    """The bytes member ``key`` of an open ``NpzFile`` declares in its .npy header (0 where it
    is no .npy array: the member's own read reports that)."""
    try:
        with npz.zip.open(f"{key}.npy") as f:
            version = np.lib.format.read_magic(f)
            read = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            shape, _, dtype = read(f)
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error):
        return 0
    return int(np.prod(shape, dtype=np.float64) * dtype.itemsize)


def _check_declared_sizes(npz, where: str) -> None:
    """Refuse, before decompressing anything, an archive whose headers declare more than the
    memory budget (a 10 MB file can declare 20 GiB of zeros)."""
    declared = {f"field {key!r}": _declared_bytes(npz, key) for key in npz.files}
    problem = over_budget(declared)
    if problem:
        raise DatasetError(f"{where}: loading it {problem}")


def _num_actions(value: np.ndarray, largest: int, where: str) -> int:
    """The ``num_actions`` field as a size: one positive whole number, large enough for the
    data's actions and not absurdly larger (:func:`check_discrete_size`)."""
    if value.size != 1:
        raise DatasetError(
            f"{where}: field 'num_actions' has shape {value.shape}; expected one number"
        )
    number = value.reshape(()).item()
    if value.dtype.kind == "b" or not np.isfinite(number) or number != int(number) or number < 1:
        raise DatasetError(f"{where}: field 'num_actions' is {number!r}; expected an integer >= 1")
    if int(number) <= largest:
        raise DatasetError(
            f"{where}: field 'num_actions' is {int(number)} but 'actions' go up to {largest}"
        )
    check_discrete_size(int(number), largest, f"{where}: field 'num_actions'")
    return int(number)


def _action_bound(
    arrays: dict[str, np.ndarray], key: str, default: float, width: int, where: str
) -> np.ndarray:
    """``action_low`` / ``action_high`` as (width,) float32: a scalar or one value per column."""
    if key not in arrays:
        return np.full(width, default, dtype=np.float32)
    value = arrays[key]
    if value.size not in (1, width):
        raise DatasetError(
            f"{where}: field {key!r} has shape {value.shape}; expected a scalar or ({width},), "
            "one bound per action column"
        )
    if np.isnan(value).any():
        raise DatasetError(f"{where}: field {key!r} contains NaN")
    with np.errstate(over="ignore"):
        return np.broadcast_to(value.reshape(-1), (width,)).astype(np.float32)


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
