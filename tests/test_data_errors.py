"""Every bad dataset gives a DatasetError naming the file and the field; the CLI exits 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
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


def _npy_renamed(tmp_path):
    path = tmp_path / "array.npz"
    with path.open("wb") as fh:
        np.save(fh, np.zeros((7, 3), np.float32))
    return str(path)


def _zip_with(tmp_path, name, member, content):
    """A valid .npz plus one extra zip member (np.savez writes a plain zip)."""
    path = Path(npz_with(tmp_path, name))
    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr(member, content)
    return str(path)


def _minari_with(dataset_id, observations, actions, obs_space, act_space, rewards=None):
    """A one-episode local Minari dataset holding exactly these arrays."""
    import minari
    from minari.data_collector import EpisodeBuffer

    steps = len(actions)
    buffer = EpisodeBuffer(
        observations=observations,
        actions=actions,
        rewards=[0.0] * steps if rewards is None else rewards,
        terminations=[False] * (steps - 1) + [True],
        truncations=[False] * steps,
    )
    minari.create_dataset_from_buffers(
        dataset_id,
        [buffer],
        observation_space=obs_space,
        action_space=act_space,
        algorithm_name="t",
        author="t",
        author_email="t@t.invalid",
        code_permalink="https://example.invalid",
        data_format="hdf5",
    )
    return dataset_id


def _minari_big_float64(tmp_path):
    obs = np.zeros((3, 2))
    obs[1, 0] = 1e300
    return _minari_with(
        "test/f64-v0",
        obs,
        np.zeros((2, 1), np.float32),
        gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
        gym.spaces.Box(-1, 1, (1,), np.float32),
    )


def _minari_huge_discrete(tmp_path):
    return _minari_with(
        "test/huge-discrete-v0",
        np.zeros((3, 2), np.float32),
        np.array([0, 2]),
        gym.spaces.Box(-5, 5, (2,), np.float32),
        gym.spaces.Discrete(10**9),
    )


def _minari_obs_dim0(tmp_path):
    return _minari_with(
        "test/obs0-v0",
        np.zeros((3, 0), np.float32),
        np.zeros((2, 1), np.float32),
        gym.spaces.Box(-5, 5, (0,), np.float32),
        gym.spaces.Box(-1, 1, (1,), np.float32),
    )


def _minari_act_dim0(tmp_path):
    return _minari_with(
        "test/act0-v0",
        np.zeros((3, 2), np.float32),
        np.zeros((2, 0), np.float32),
        gym.spaces.Box(-5, 5, (2,), np.float32),
        gym.spaces.Box(-1, 1, (0,), np.float32),
    )


def _minari_2d_rewards(tmp_path):
    """Rewards (T, 2) written into a valid dataset's HDF5 file (Minari itself stores (T,))."""
    import h5py

    make_minari_dataset("test/rewards2d-v0", [3, 3])
    data = Path(os.environ["MINARI_DATASETS_PATH"]) / "test/rewards2d-v0/data/main_data.hdf5"
    with h5py.File(data, "r+") as f:
        del f["episode_0"]["rewards"]
        f["episode_0"].create_dataset("rewards", data=np.zeros((3, 2)))
    return "test/rewards2d-v0"


def _folder_npz(tmp_path):
    (tmp_path / "folder.npz").mkdir()
    return str(tmp_path / "folder.npz")


CASES = {
    "missing file": (lambda t: str(t / "nope.npz"), ["nope.npz", "no such file"]),
    "a folder named .npz": (_folder_npz, ["folder.npz", "not a regular file"]),
    "a device": (lambda t: "/dev/zero", ["/dev/zero", "not a regular file"]),
    "a folder": (lambda t: str(t), ["not a regular file"]),
    "uint64 action beyond int64": (
        lambda t: npz_with(t, actions=np.array([0, 1, 0, 1, 0, 1, 2**63 + 5], np.uint64)),
        ["bad.npz", "'actions'", "64-bit"],
    ),
    "malformed minari id": (lambda t: "not a dataset id!", ["not a dataset id", "Minari"]),
    "unknown minari id": (
        lambda t: "nobody/nothing-v0",
        ["nobody/nothing-v0", "minari download nobody/nothing-v0"],
    ),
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
    # float64 values beyond float32's range become inf in the store
    "observations beyond float32": (
        lambda t: npz_with(t, observations=np.full((7, 3), 1e300)),
        ["bad.npz", "'observations'", "float32", "step 0"],
    ),
    "rewards beyond float32": (
        lambda t: npz_with(t, rewards=np.array([0, 0, 0, 1e39, 0, 0, 0])),
        ["bad.npz", "'rewards'", "float32", "step 3"],
    ),
    "next_observations beyond float32": (
        lambda t: npz_with(t, next_observations=np.full((7, 3), -1e300)),
        ["bad.npz", "'next_observations'", "float32"],
    ),
    "actions beyond float32": (
        lambda t: npz_with(t, actions=np.full((7, 2), 1e300)),
        ["bad.npz", "'actions'", "float32"],
    ),
    "next_observations of another width": (
        lambda t: npz_with(t, next_observations=np.zeros((7, 5), np.float32)),
        ["bad.npz", "'next_observations'", "5 columns", "'observations' has 3"],
    ),
    "num_actions absurd": (
        lambda t: npz_with(t, discrete=True, num_actions=np.int64(10**9)),
        ["bad.npz", "'num_actions'", "1000000000", "1024"],
    ),
    "num_actions vector": (
        lambda t: npz_with(t, discrete=True, num_actions=np.array([4, 5])),
        ["bad.npz", "'num_actions'", "shape (2,)"],
    ),
    "num_actions nan": (
        lambda t: npz_with(t, discrete=True, num_actions=np.float64(np.nan)),
        ["bad.npz", "'num_actions'", "nan"],
    ),
    "num_actions complex": (
        lambda t: npz_with(t, discrete=True, num_actions=np.complex128(4 + 1j)),
        ["bad.npz", "'num_actions'", "complex"],
    ),
    "num_actions fractional": (
        lambda t: npz_with(t, discrete=True, num_actions=np.float64(4.5)),
        ["bad.npz", "'num_actions'", "4.5"],
    ),
    "num_actions below the actions": (
        lambda t: npz_with(
            t, discrete=True, actions=np.array([0, 1, 5, 2, 0, 0, 1]), num_actions=3
        ),
        ["bad.npz", "'num_actions'", "up to 5"],
    ),
    "num_actions with float actions": (
        lambda t: npz_with(t, num_actions=4),
        ["bad.npz", "'num_actions'", "floats"],
    ),
    "observation dimension 0": (
        lambda t: npz_with(t, observations=np.zeros((7, 0), np.float32)),
        ["bad.npz", "'observations'", "(7, 0)"],
    ),
    "action dimension 0": (
        lambda t: npz_with(t, actions=np.zeros((7, 0), np.float32)),
        ["bad.npz", "'actions'", "(7, 0)"],
    ),
    "action_low of the wrong shape": (
        lambda t: npz_with(t, action_low=np.array([-1.0, -1.0, -1.0])),
        ["bad.npz", "'action_low'", "(3,)", "(2,)"],
    ),
    "action_low above action_high": (
        lambda t: npz_with(t, action_low=np.float32(1), action_high=np.float32(-1)),
        ["bad.npz", "'action_low'", "'action_high'"],
    ),
    "action bounds with integer actions": (
        lambda t: npz_with(t, discrete=True, action_low=np.float32(-1)),
        ["bad.npz", "'action_low'", "integers"],
    ),
    "scalar observations": (
        lambda t: npz_with(t, observations=np.float32(1)),
        ["bad.npz", "'observations'", "scalar"],
    ),
    "2-D rewards": (
        lambda t: npz_with(t, rewards=np.zeros((7, 2), np.float32)),
        ["bad.npz", "'rewards'", "(7, 2)"],
    ),
    "2-D terminations": (
        lambda t: npz_with(t, terminations=np.zeros((7, 2), bool)),
        ["bad.npz", "'terminations'", "(7, 2)"],
    ),
    ".npy renamed .npz": (_npy_renamed, ["array.npz", ".npy array"]),
    "zip with a non-.npy member": (
        lambda t: _zip_with(t, "extra.npz", "readme.txt", "hello"),
        ["extra.npz", "'readme.txt'", "not a .npy array"],
    ),
    "zip member that is not .npy data": (
        lambda t: _zip_with(t, "junk.npz", "junk.npy", "not an array"),
        ["junk.npz", "'junk'", "not a .npy array"],
    ),
    "minari observations beyond float32": (
        _minari_big_float64,
        ["main_data.hdf5", "'observations'", "float32", "step 1"],
    ),
    "minari huge discrete action space": (
        _minari_huge_discrete,
        ["main_data.hdf5", "Discrete(1000000000)", "1024"],
    ),
    "minari observation dimension 0": (_minari_obs_dim0, ["main_data.hdf5", "'observations'"]),
    "minari action dimension 0": (_minari_act_dim0, ["main_data.hdf5", "'actions'"]),
    "minari 2-D rewards": (_minari_2d_rewards, ["main_data.hdf5", "'rewards'", "(3, 2)"]),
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


def test_env_spaces_are_checked_against_the_data(tmp_path):
    from d2t2.data.sources import check_env_spaces

    box = load_trajectories(npz_with(tmp_path, "box.npz"))  # obs 3, actions 2 in [-1, 1]
    obs3, act2 = gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,))
    check_env_spaces(obs3, act2, box, "env-ok")
    bad = [
        (gym.spaces.Box(-1, 1, (4,)), act2, ["box.npz", "env-w", "4 columns", "3"]),
        (obs3, gym.spaces.Box(-1, 1, (3,)), ["box.npz", "2 continuous actions"]),
        (obs3, gym.spaces.Discrete(2), ["Discrete(2)", "continuous"]),
        (obs3, gym.spaces.Box(-0.5, 0.5, (2,)), ["outside the env's bounds [-0.5, 0.5]"]),
        (gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (3,))}), act2, ["{'a': 3}"]),
    ]
    for obs_space, act_space, expected in bad:
        with pytest.raises(DatasetError) as err:
            check_env_spaces(obs_space, act_space, box, "env-w")
        assert all(text in str(err.value) for text in expected), str(err.value)
        assert "\n" not in str(err.value)

    discrete = load_trajectories(npz_with(tmp_path, "d.npz", discrete=True))  # actions 0..3
    check_env_spaces(obs3, gym.spaces.Discrete(discrete.action_dim), discrete, "env-ok")
    with pytest.raises(DatasetError, match=r"Discrete\(6\).*num_actions"):
        check_env_spaces(obs3, gym.spaces.Discrete(6), discrete, "env-d")

    make_minari_dataset("test/dict-v0", [2, 3], dict_obs=True)
    nested = load_trajectories("test/dict-v0")
    spaces = {"observation": 4, "achieved_goal": 2, "desired_goal": 2}
    reordered = gym.spaces.Dict(
        {k: gym.spaces.Box(-1, 1, (n,)) for k, n in reversed(spaces.items())}
    )
    check_env_spaces(reordered, act2, nested, "env-dict")  # key order does not matter
    spaces["desired_goal"] = 3
    wider = gym.spaces.Dict({k: gym.spaces.Box(-1, 1, (n,)) for k, n in spaces.items()})
    with pytest.raises(DatasetError, match="desired_goal"):
        check_env_spaces(wider, act2, nested, "env-dict")


def test_a_real_env_fits_its_recipe_data():
    import d2t2  # noqa: F401  (registers the d2t2/ environments)
    from d2t2.collect import make_dataset
    from d2t2.data.sources import check_env_spaces

    store = load_trajectories(make_dataset("frozenlake", episodes=3))
    env = gym.make("d2t2/StochasticFrozenLake-v0")
    check_env_spaces(env.observation_space, env.action_space, store, "FrozenLake")
    eight = gym.make("d2t2/StochasticFrozenLake-v0", map_name="8x8")
    with pytest.raises(DatasetError, match="64 columns"):
        check_env_spaces(eight.observation_space, eight.action_space, store, "FrozenLake 8x8")
