"""Dataset recipes at a tiny size: Minari output, metadata, reproducibility, and input errors."""

from __future__ import annotations

import importlib.util
import json

import minari
import numpy as np
import pytest
from minari.dataset.minari_dataset import parse_dataset_id
from minari.storage.datasets_root_dir import get_dataset_path

from d2t2.cli import main
from d2t2.collect import RECIPES, make_dataset
from d2t2.collect.common import parse_params, validate_dataset_id
from d2t2.envs.frozenlake import (
    discounted_optimal_policy,
    optimal_success_probability,
    policy_success_probability,
    shortest_path_policy,
    transition_model,
)
from d2t2.errors import ConfigError


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    """Every test writes into its own Minari root, never ~/.minari."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def make(recipe, episodes=3, seed=0, dataset_id=None, force=False, **overrides):
    return make_dataset(
        recipe,
        dataset_id=dataset_id,
        seed=seed,
        episodes=episodes,
        overrides={k: str(v) for k, v in overrides.items()},
        force=force,
    )


def episodes_of(dataset):
    return list(dataset.iterate_episodes())


def check_minari_dataset(dataset_id, n_episodes):
    dataset = minari.load_dataset(dataset_id)
    meta = dataset.storage.metadata
    assert dataset.total_episodes == n_episodes
    assert meta["ref_min_score"] < meta["ref_max_score"]
    assert meta["description"] and meta["algorithm_name"]
    assert meta["data_format"] == "hdf5"
    for ep in episodes_of(dataset):
        obs = ep.observations
        first = obs if not isinstance(obs, dict) else next(iter(obs.values()))
        assert len(first) == len(ep.rewards) + 1  # T+1 observations
        assert ep.terminations[-1] or ep.truncations[-1]
    assert dataset_id in minari.list_local_datasets()
    return dataset, json.loads(meta["d2t2_recipe"])


def test_frozenlake_recipe(minari_root):
    dataset_id = make("frozenlake", episodes=5, p=0.3)
    assert dataset_id == "d2t2/frozenlake-4x4-p0_3-v0"
    dataset, record = check_minari_dataset(dataset_id, 5)
    env = dataset.recover_environment()
    assert env.spec.id == "d2t2/StochasticFrozenLake-v0"
    assert env.spec.kwargs["p"] == 0.3 and env.spec.max_episode_steps == 100
    assert env.unwrapped.p == 0.3
    meta = dataset.storage.metadata
    assert meta["ref_max_score"] == pytest.approx(record["optimal_success"])
    # epsilon unset: the behaviour's default, DoC's 0.4, recorded as resolved
    assert record["params"]["epsilon"] is None and record["epsilon"] == 0.4
    assert record["episodes"] == 5
    assert all(len(ep.rewards) <= 100 for ep in episodes_of(dataset))


def test_frozenlake_custom_map_and_optimal_behaviour():
    dataset_id = make("frozenlake", episodes=2, map_name="SFF,FHF,FFG", behaviour="optimal", p=1)
    assert dataset_id.startswith("d2t2/frozenlake-custom3x3_") and "behaviouroptimal" in dataset_id
    dataset, record = check_minari_dataset(dataset_id, 2)
    assert dataset.recover_environment().unwrapped.desc_rows == ["SFF", "FHF", "FFG"]
    assert record["optimal_success"] == pytest.approx(1.0)


def test_frozenlake_shortest_path_is_the_risky_policy():

    risky = shortest_path_policy("4x4")
    # down, right, down, left / down, -, down, - / right, down, down, - / -, right, right, -
    np.testing.assert_array_equal(risky, [1, 2, 1, 0, 1, 0, 1, 0, 2, 1, 1, 0, 0, 2, 2, 0])
    probs = np.eye(4)[risky]
    assert policy_success_probability(probs, "4x4", 1.0) == pytest.approx(1.0)  # optimal at p=1
    assert policy_success_probability(probs, "4x4", 0.6) == pytest.approx(0.38335, abs=1e-4)


def test_frozenlake_mixture_records_the_exact_success_of_each_behaviour():
    dataset_id = make("frozenlake", episodes=30, behaviour="mixture")
    _, record = check_minari_dataset(dataset_id, 30)
    assert record["epsilon"] == 0.1 and record["risky_share"] == 0.8
    assert 0 < record["risky_episodes"] < 30
    assert record["risky_success"] == pytest.approx(0.38335, abs=1e-4)
    assert record["good_success"] == pytest.approx(record["optimal_success"])
    # epsilon-greedy costs both behaviours; the mixture's expectation is the share-weighted one
    assert record["risky_success_expected"] < record["risky_success"]
    assert record["good_success_expected"] < record["good_success"]
    expected = 0.8 * record["risky_success_expected"] + 0.2 * record["good_success_expected"]
    assert record["behaviour_success_expected"] == pytest.approx(expected)
    # the greedy cloner of the mixture sits between its parts: mostly the risky path
    assert record["risky_success"] <= record["greedy_success"] < record["good_success"]
    params = parse_params(RECIPES["frozenlake"], {"behaviour": "mixture"})
    assert RECIPES["frozenlake"].default_episodes(params) == 2000


def test_frozenlake_mixture_with_a_stationary_good_policy_leaves_room_above_the_data():
    """issue 30: the good episodes follow the best stationary policy, below the time-dependent
    optimum, so cloning the best behaviour in the data cannot reach the optimum."""
    dataset_id = make("frozenlake", episodes=20, behaviour="mixture", good="stationary")
    assert dataset_id == "d2t2/frozenlake-4x4-p0_6-behaviourmixture-goodstationary-v0"
    dataset, record = check_minari_dataset(dataset_id, 20)
    assert record["good"] == "stationary"
    assert record["good_success"] == pytest.approx(0.7245, abs=1e-4)
    assert record["good_success"] < record["optimal_success"] - 0.09
    assert "best stationary policy" in dataset.storage.metadata["description"]
    # the default good policy is still the optimum, under the same id as before
    assert make("frozenlake", episodes=2, behaviour="mixture") == (
        "d2t2/frozenlake-4x4-p0_6-behaviourmixture-v0"
    )


def test_discounted_optimal_policy_is_stationary_and_below_the_finite_horizon_optimum():
    trans, reward, terminal, _ = transition_model("4x4", 0.6)
    policy = discounted_optimal_policy(trans, reward, terminal, 0.99)
    assert policy.shape == (16,)
    stationary = policy_success_probability(np.eye(4)[policy], "4x4", 0.6)
    assert stationary == pytest.approx(0.7245, abs=1e-4)
    assert stationary < optimal_success_probability("4x4", 0.6) - 0.09
    # on the deterministic map the discount only breaks ties: it reaches the goal surely
    trans, reward, terminal, _ = transition_model("4x4", 1.0)
    policy = discounted_optimal_policy(trans, reward, terminal, 0.99)
    assert policy_success_probability(np.eye(4)[policy], "4x4", 1.0) == pytest.approx(1.0)


def test_frozenlake_weak_behaviour_is_q_learning_stopped_early():
    weak = make("frozenlake", episodes=5, behaviour="weak", seed=3)
    trained = make("frozenlake", episodes=5, seed=3)
    _, weak_record = check_minari_dataset(weak, 5)
    _, record = check_minari_dataset(trained, 5)
    assert weak_record["epsilon"] == 0.4 and weak_record["params"]["weak_sweeps"] == 20
    assert weak_record["greedy_success"] < record["greedy_success"] - 0.2
    same = make("frozenlake", episodes=5, seed=3, q_sweeps=20)
    _, same_record = check_minari_dataset(same, 5)
    assert same_record["greedy_success"] == pytest.approx(weak_record["greedy_success"])


def test_tailgate_recipe_records_crash_rate():
    dataset_id = make("tailgate", episodes=6, d_mark=30, ref_episodes=2)
    assert dataset_id == "d2t2/tailgate-d30-ref_episodes2-v0"
    dataset, record = check_minari_dataset(dataset_id, 6)
    assert 0.0 <= record["stats"]["crash_rate"] <= 1.0
    assert "crash rate" in dataset.storage.metadata["description"]
    env = dataset.recover_environment()
    assert env.unwrapped.d_mark == 30.0
    ep = episodes_of(dataset)[0]
    assert ep.observations.shape[1] == 4 and ep.actions.shape[1] == 1


def test_gambling_recipe_holds_both_gamble_outcomes():
    dataset_id = make("gambling", episodes=60)
    assert dataset_id == "d2t2/gambling-v0"
    dataset, _ = check_minari_dataset(dataset_id, 60)
    meta = dataset.storage.metadata
    assert meta["ref_max_score"] == pytest.approx(3.0)
    assert meta["ref_min_score"] == pytest.approx(-6.0)
    episodes = episodes_of(dataset)
    rewards = np.concatenate([ep.rewards for ep in episodes])
    assert set(np.unique(rewards)) == {-15.0, 0.0, 1.0, 5.0}  # step 0 pays nothing
    assert all(len(ep.rewards) == 4 for ep in episodes)  # 3 decisions + the pay-out step
    env = dataset.recover_environment().unwrapped
    assert env.steps == 3 and env.state == "choice"
    # the step-index-only variant keeps its own id and layout
    hidden = make("gambling", episodes=5, state="step")
    assert hidden == "d2t2/gambling-statestep-v0"
    ep = episodes_of(check_minari_dataset(hidden, 5)[0])[0]
    assert ep.observations.shape == (4, 4) and set(np.unique(ep.rewards)) <= {-15.0, 1.0, 5.0}


def test_pointmaze_recipe():
    pytest.importorskip("gymnasium_robotics")
    dataset_id = make("pointmaze", episodes=2, maze="umaze", ref_episodes=1)
    dataset, record = check_minari_dataset(dataset_id, 2)
    ep = episodes_of(dataset)[0]
    assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert ep.actions.shape == (300, 2) and np.abs(ep.actions).max() <= 1.0
    assert "success_rate" in record["stats"]
    env = dataset.recover_environment()
    assert env.spec.id == "PointMaze_UMaze-v3"


def test_pointmaze_without_gymnasium_robotics(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "gymnasium_robotics" else real(name, *a),
    )
    with pytest.raises(ConfigError, match=r"pip install 'd2t2\[tasks\]'"):
        make("pointmaze")


def test_episodes_are_reproducible_under_the_seed():
    a = make("tailgate", episodes=3, seed=5, dataset_id="tg/a-v0", ref_episodes=1)
    b = make("tailgate", episodes=3, seed=5, dataset_id="tg/b-v0", ref_episodes=1)
    c = make("tailgate", episodes=3, seed=6, dataset_id="tg/c-v0", ref_episodes=1)
    ea, eb, ec = (episodes_of(minari.load_dataset(i)) for i in (a, b, c))
    for x, y in zip(ea, eb, strict=True):
        np.testing.assert_array_equal(x.observations, y.observations)
        np.testing.assert_array_equal(x.actions, y.actions)
    assert not np.array_equal(ea[0].observations, ec[0].observations)
    fa = episodes_of(minari.load_dataset(make("frozenlake", 4, seed=1, dataset_id="fl/a-v0")))
    fb = episodes_of(minari.load_dataset(make("frozenlake", 4, seed=1, dataset_id="fl/b-v0")))
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x.actions, y.actions)


def test_default_ids_are_valid_minari_ids():
    cases = {
        ("frozenlake", (("p", "0.6"),)): "d2t2/frozenlake-4x4-p0_6-v0",
        ("frozenlake", (("epsilon", "0.2"),)): "d2t2/frozenlake-4x4-p0_6-epsilon0_2-v0",
        ("frozenlake", (("map_name", "8x8"), ("p", "1"))): "d2t2/frozenlake-8x8-p1-v0",
        ("tailgate", (("d_mark", "50"),)): "d2t2/tailgate-d50-v0",
        ("tailgate", (("d_mark", "32.5"),)): "d2t2/tailgate-d32_5-v0",
        ("pointmaze", (("maze", "umaze"),)): "d2t2/pointmaze-umaze-v0",
        ("gambling", ()): "d2t2/gambling-v0",
        ("gambling", (("lose", "-20"),)): "d2t2/gambling-losem20-v0",
        ("gambling", (("state", "step"),)): "d2t2/gambling-statestep-v0",
    }
    for (name, overrides), expected in cases.items():
        recipe = RECIPES[name]
        dataset_id = recipe.default_id(parse_params(recipe, dict(overrides)))
        assert dataset_id == expected
        parse_dataset_id(validate_dataset_id(dataset_id))


@pytest.mark.parametrize(
    ("recipe", "overrides", "match"),
    [
        ("frozenlake", {"foo": "1"}, r"no parameter 'foo' \(valid keys: p, map_name, epsilon"),
        ("frozenlake", {"p": "high"}, r"p='high': must be a number \(valid keys"),
        ("frozenlake", {"p": "1.5"}, r"p=1.5: must lie in \[0, 1\]"),
        ("frozenlake", {"behaviour": "dqn"}, r"must be one of qlearning, weak, mixture, optimal"),
        ("frozenlake", {"good": "best"}, r"good='best': must be one of optimal, stationary"),
        ("frozenlake", {"map_name": "SXG"}, r"map_name="),
        ("tailgate", {"d_mark": "inf"}, r"finite"),
        ("tailgate", {"ref_episodes": "2.5"}, r"must be an integer"),
        ("gambling", {"p_win": "1"}, r"p_win=1.0"),
        ("nosuch", {}, r"unknown recipe 'nosuch': choose one of frozenlake"),
    ],
)
def test_bad_overrides(recipe, overrides, match, minari_root):
    with pytest.raises(ConfigError, match=match):
        make_dataset(recipe, dataset_id=None, seed=0, episodes=2, overrides=overrides, force=False)
    assert not minari_root.exists() or not any(minari_root.rglob("data"))


@pytest.mark.parametrize("bad", ["no-version", "bad.name-v0", "d2t2/", "a b-v0", "../x-v0", "-v0"])
def test_bad_id_creates_nothing(bad, minari_root):
    with pytest.raises(ConfigError, match="invalid dataset id"):
        make("gambling", dataset_id=bad)
    assert not minari_root.exists() or not any(minari_root.iterdir())


def test_existing_dataset_needs_force_and_failed_replace_keeps_it(minari_root, monkeypatch):
    dataset_id = make("gambling", episodes=4)
    with pytest.raises(ConfigError, match="--force"):
        make("gambling", episodes=5)
    assert minari.load_dataset(dataset_id).total_episodes == 4
    with pytest.raises(ConfigError, match="nest inside"):
        make("gambling", dataset_id=f"{dataset_id}/inner-v0")

    def broken(dataset_id, **kwargs):
        # fails half-way, where Minari would be writing
        (get_dataset_path(dataset_id) / "data").mkdir(parents=True)
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", broken)
    with pytest.raises(RuntimeError):
        make("gambling", episodes=6, force=True)
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    assert minari.load_dataset(dataset_id).total_episodes == 4  # the old dataset is back
    assert not [p for p in (minari_root / "d2t2").iterdir() if p.is_dir() and p.name[0] == "."]
    assert not [p for p in minari_root.iterdir() if p.is_dir() and p.name.startswith(".")]

    make("gambling", episodes=6, force=True)
    assert minari.load_dataset(dataset_id).total_episodes == 6
    assert list(minari.list_local_datasets()) == [dataset_id]


def test_failed_first_write_leaves_nothing(minari_root, monkeypatch):
    def broken(dataset_id, **kwargs):
        (get_dataset_path(dataset_id) / "data").mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(minari, "create_dataset_from_buffers", broken)
    with pytest.raises(KeyboardInterrupt):
        make("gambling", episodes=2)
    assert not (minari_root / "d2t2" / "gambling-v0").exists()
    assert not [p for p in (minari_root / "d2t2").iterdir() if p.is_dir()]


def test_cli_data_make(capsys):
    assert main(["data", "make", "gambling", "steps=2", "--episodes", "3", "--seed", "2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == "d2t2/gambling-steps2-v0"
    assert minari.load_dataset(out[-1]).total_episodes == 3
    assert main(["data", "make", "gambling", "bogus=1", "--episodes", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("d2t2: error: recipe 'gambling' has no parameter")
