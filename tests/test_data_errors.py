"""Every bad dataset gives a DatasetError naming the file and the field; the CLI exits 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from d2t2.cli import main
from d2t2.data import load_trajectories
from d2t2.errors import DatasetError
from tests.factories import make_minari_dataset, random_episode_arrays, write_npz


def npz_with(tmp_path, name="bad.npz", **changes):
    arrays = random_episode_arrays([3, 4], discrete=changes.pop("discrete", False))
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    return write_npz(tmp_path / name, **arrays)


def _corrupt_minari(tmp_path, how):
    make_minari_dataset("test/corrupt-v0", [3, 3])
    data = Path(os.environ["MINARI_DATASETS_PATH"]) / "test/corrupt-v0/data/main_data.hdf5"
    content = data.read_bytes()
    if how == "empty":
        data.write_bytes(b"")
    elif how == "truncated":
        data.write_bytes(content[: len(content) // 3])
    else:
        data.write_bytes(b"this is not hdf5\n" * 20)
    return "test/corrupt-v0"


def _minari_bad_actions(tmp_path):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    buffer = EpisodeBuffer(
        observations=np.zeros((3, 2), np.float32),
        actions=np.full((2, 1), 3.0, np.float32),  # the space is [-1, 1]
        rewards=[0.0, 1.0],
        terminations=[False, True],
        truncations=[False, False],
    )
    minari.create_dataset_from_buffers(
        "test/badact-v0",
        [buffer],
        observation_space=gym.spaces.Box(-5, 5, (2,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (1,), np.float32),
        algorithm_name="t",
        author="t",
        author_email="t@t.invalid",
        code_permalink="https://example.invalid",
        data_format="hdf5",
    )
    return "test/badact-v0"


def _minari_empty_episode(tmp_path):
    """An episode with zero steps, written straight into a valid dataset's HDF5 file."""
    import h5py

    make_minari_dataset("test/empty-episode-v0", [2, 2])
    data = Path(os.environ["MINARI_DATASETS_PATH"]) / "test/empty-episode-v0/data/main_data.hdf5"
    with h5py.File(data, "r+") as f:
        episode = f["episode_1"]
        for key in ("actions", "rewards", "terminations", "truncations"):
            values = episode[key][:0]
            del episode[key]
            episode.create_dataset(key, data=values)
        obs = episode["observations"][:1]
        del episode["observations"]
        episode.create_dataset("observations", data=obs)
    return "test/empty-episode-v0"


def _zero_byte(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    return str(path)


def _truncated(tmp_path):
    good = Path(npz_with(tmp_path, "good.npz"))
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(good.read_bytes()[:200])
    return str(bad)


def _not_npz(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("observations,actions\n1,2\n")
    return str(path)


def _object_array(tmp_path):
    arrays = random_episode_arrays([2, 2])
    arrays["rewards"] = np.array([1, "a", None, 2.0], dtype=object)
    path = tmp_path / "pickled.npz"
    np.savez(path, **arrays, allow_pickle=True)
    return str(path)


CASES = {
    "missing file": (lambda t: str(t / "nope.npz"), ["nope.npz", "no such file"]),
    "malformed minari id": (lambda t: "not a dataset id!", ["not a dataset id", "Minari"]),
    "unknown minari id": (lambda t: "nobody/nothing-v0", ["nobody/nothing-v0", "d2t2 data make"]),
    "zero-byte npz": (_zero_byte, ["empty.npz", "empty"]),
    "truncated npz": (_truncated, ["truncated.npz"]),
    "non-npz file": (_not_npz, ["notes.npz"]),
    "zero-byte hdf5": (lambda t: _corrupt_minari(t, "empty"), ["main_data.hdf5"]),
    "truncated hdf5": (lambda t: _corrupt_minari(t, "truncated"), ["main_data.hdf5"]),
    "non-hdf5 file": (lambda t: _corrupt_minari(t, "text"), ["main_data.hdf5"]),
    "different lengths": (
        lambda t: npz_with(t, rewards=np.zeros(5, np.float32)),
        ["bad.npz", "rows"],
    ),
    "missing array": (lambda t: npz_with(t, actions=None), ["bad.npz", "'actions'"]),
    "nan observation": (
        lambda t: npz_with(t, observations=np.full((7, 3), np.nan, np.float32)),
        ["bad.npz", "'observations'", "NaN"],
    ),
    "inf reward": (
        lambda t: npz_with(t, rewards=np.array([0, 1, np.inf, 0, 0, 0, 0], np.float32)),
        ["bad.npz", "'rewards'", "step 2"],
    ),
    "no steps": (
        lambda t: write_npz(
            t / "bad.npz",
            observations=np.zeros((0, 3), np.float32),
            actions=np.zeros((0, 2), np.float32),
            rewards=np.zeros(0, np.float32),
            terminations=np.zeros(0, bool),
            truncations=np.zeros(0, bool),
        ),
        ["bad.npz", "no steps"],
    ),
    "episode of length 0": (_minari_empty_episode, ["main_data.hdf5", "length 0"]),
    "terminations not 0/1": (
        lambda t: npz_with(t, terminations=np.array([0, 0, 2, 0, 0, 0, 1])),
        ["bad.npz", "'terminations'", "0/1"],
    ),
    "string array": (
        lambda t: npz_with(t, rewards=np.array(["a"] * 7)),
        ["bad.npz", "'rewards'", "string"],
    ),
    "object array": (_object_array, ["pickled.npz", "'rewards'", "unpickle"]),
    "actions outside box": (
        lambda t: npz_with(
            t,
            actions=np.full((7, 2), 2.0, np.float32),
            action_low=np.float32(-1),
            action_high=np.float32(1),
        ),
        ["bad.npz", "'actions'", "outside the action space"],
    ),
    "negative discrete action": (
        lambda t: npz_with(t, discrete=True, actions=np.array([0, 1, -1, 2, 0, 0, 1])),
        ["bad.npz", "'actions'", "outside the action space"],
    ),
    "minari actions outside box": (
        _minari_bad_actions,
        ["main_data.hdf5", "'actions'", "outside the action space"],
    ),
}


def snapshot(*roots: Path) -> dict[str, tuple[int, float]]:
    files = {}
    for root in roots:
        for path in root.rglob("*"):
            if path.is_file():
                files[str(path)] = (path.stat().st_size, path.stat().st_mtime)
    return files


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_a_clear_dataset_error_and_writes_nothing(case, tmp_path, capsys):
    make, expected = CASES[case]
    source = make(tmp_path)
    roots = (tmp_path, Path(os.environ["MINARI_DATASETS_PATH"]))
    before = snapshot(*roots)
    with pytest.raises(DatasetError) as err:
        load_trajectories(source)
    for text in expected:
        assert text in str(err.value), (case, str(err.value))
    capsys.readouterr()
    assert main(["data", "info", source]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("d2t2: error:"), captured.err
    assert "Traceback" not in captured.err and captured.out == ""
    assert snapshot(*roots) == before


def test_console_script_exits_2_without_traceback(tmp_path):
    script = Path(sys.executable).with_name("d2t2")
    result = subprocess.run(
        [str(script), "data", "info", str(tmp_path / "missing.npz")],
        capture_output=True,
        text=True,
        env={**os.environ},
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "Traceback" not in result.stderr
    assert "missing.npz" in result.stderr


def test_data_info_json_describes_an_npz(tmp_path, capsys):
    path = write_npz(tmp_path / "d.npz", **random_episode_arrays([3, 5, 4]))
    assert main(["data", "info", path, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 3 and summary["steps"] == 12
    assert summary["length_min"] == 3 and summary["length_max"] == 5
    assert summary["return_min"] <= summary["return_mean"] <= summary["return_max"]
    assert "Box" in summary["action_space"]


def test_data_info_describes_a_minari_dataset(capsys):
    make_minari_dataset("test/info-v0", [2, 6], dict_obs=True)
    assert main(["data", "info", "test/info-v0"]) == 0
    out = capsys.readouterr().out
    assert "test/info-v0" in out and "episodes" in out and "desired_goal" in out
    assert main(["data", "info", "test/info-v0", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 8 and summary["obs_dim"] == 8
