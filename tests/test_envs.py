"""The project's environments: API checks, seeding, dynamics, the exact FrozenLake solution and
the task-defined outcomes."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import d2t2  # noqa: F401  (registers the environments)
from d2t2.envs import FROZENLAKE_ID, GAMBLING_ID, TAILGATE_ID, register_envs
from d2t2.envs.frozenlake import (
    AGENT_COLOUR,
    LAKE_COLOURS,
    StochasticFrozenLakeEnv,
    empirical_model,
    finite_horizon_value_iteration,
    optimal_policy,
    optimal_success_probability,
    policy_success_probability,
    resolve_desc,
    transition_model,
)
from d2t2.envs.gambling import CHOICES, GAMBLE, OUTCOMES, SURE, GamblingEnv
from d2t2.envs.outcomes import episode_outcome, outcome_rates
from d2t2.envs.tailgate import TailgateEnv


def run_episode(env, policy, seed=None, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    observations, rewards, infos = [obs], [], []
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), np.array(rewards), terminated, infos


# --- registration ---------------------------------------------------------------------------


def test_register_envs_is_idempotent_and_import_is_light():
    register_envs()
    register_envs()
    for env_id in (FROZENLAKE_ID, TAILGATE_ID, GAMBLING_ID):
        assert env_id in gym.registry
    assert gym.spec(FROZENLAKE_ID).max_episode_steps == 100
    assert gym.spec(TAILGATE_ID).max_episode_steps == 40
    code = "import sys, d2t2; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


#: Every id under the d2t2/ namespace, as the registry holds them after ``import d2t2``.
D2T2_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("d2t2/"))


def test_the_env_checker_tests_cover_every_d2t2_env():
    assert set(D2T2_IDS) == {FROZENLAKE_ID, TAILGATE_ID, GAMBLING_ID}


def check_plain(env) -> None:
    """check_env as a plain install sees it: pygame unimportable even where it is installed
    (gymnasium's FrozenLake ``rgb_array`` needs it), and every checker warning an error."""
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        mp.setitem(sys.modules, "pygame", None)
        warnings.simplefilter("error", UserWarning)
        check_env(env)


@pytest.mark.parametrize("env_id", D2T2_IDS)
def test_every_d2t2_env_passes_the_env_checker_with_its_render_modes(env_id):
    # Made through the registry, so the checker also makes the env in each advertised mode.
    env = gym.make(env_id)
    assert env.metadata["render_modes"]
    check_plain(env.unwrapped)


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        (FROZENLAKE_ID, {"p": 0.6, "one_hot": False}),
        (FROZENLAKE_ID, {"p": 0.6, "render_mode": "rgb_array"}),
        (FROZENLAKE_ID, {"p": 0.6, "render_mode": "ansi"}),
        (TAILGATE_ID, {"d_mark": 30}),
        (TAILGATE_ID, {"d_mark": 50, "render_mode": "rgb_array"}),
        (GAMBLING_ID, {"render_mode": "ansi"}),
    ],
)
def test_env_checker_on_variants(env_id, kwargs):
    check_plain(gym.make(env_id, **kwargs).unwrapped)


# --- FrozenLake -----------------------------------------------------------------------------


def test_frozenlake_p_is_the_intended_move_probability():
    trans, reward, terminal, start = transition_model("4x4", 0.6)
    right, down, up = 2, 1, 3
    # From the start (state 0) moving right: right 0.6, down 0.2, up (wall: stay) 0.2.
    assert trans[0, right, 1] == pytest.approx(0.6)
    assert trans[0, right, 4] == pytest.approx(0.2)
    assert trans[0, right, 0] == pytest.approx(0.2)
    assert trans[0, up, 0] == pytest.approx(0.6 + 0.2)  # up and left both hit walls
    assert trans.sum(axis=2) == pytest.approx(np.ones((16, 4)))
    assert terminal.sum() == 5 and start[0] == 1.0  # 4 holes + goal
    assert reward[14, right] == pytest.approx(0.6)  # state 14 -> goal 15 when moving right
    assert trans[0, down].sum() == pytest.approx(1.0)


def test_frozenlake_observations_seeding_and_outcomes():
    env = gym.make(FROZENLAKE_ID, p=0.6)
    assert env.observation_space.shape == (16,)
    rng = np.random.default_rng(0)

    def policy(_obs):
        return int(rng.integers(4))

    first = [run_episode(env, policy, seed=3 if i == 0 else None) for i in range(5)]
    rng = np.random.default_rng(0)
    second = [run_episode(env, policy, seed=3 if i == 0 else None) for i in range(5)]
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
    for observations, rewards, terminated, infos in first:
        assert observations.sum(axis=1) == pytest.approx(np.ones(len(observations)))
        if terminated:
            assert infos[-1]["outcome"] == ("success" if rewards.sum() > 0 else "failure")
        assert len(rewards) <= 100

    # p = 1 is deterministic: right, right, down ... follows the plan exactly.
    det = StochasticFrozenLakeEnv(p=1.0, one_hot=False)
    det.reset(seed=0)
    assert det.step(2)[0] == 1 and det.step(1)[0] == 5  # 5 is a hole
    assert StochasticFrozenLakeEnv(desc=["SFG"], one_hot=False).n_states == 3


def test_frozenlake_renders_its_map_and_the_agent_without_pygame(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)
    env = StochasticFrozenLakeEnv(p=1.0, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (4 * 32, 4 * 32, 3)

    def cell_centre(state):
        row, col = divmod(state, 4)
        return tuple(frame[row * 32 + 16, col * 32 + 16])

    assert cell_centre(0) == AGENT_COLOUR  # the agent starts on S
    assert cell_centre(5) == LAKE_COLOURS["H"] and cell_centre(15) == LAKE_COLOURS["G"]
    env.step(2)  # p = 1: right, for sure
    frame = env.render()
    assert cell_centre(1) == AGENT_COLOUR and cell_centre(0) == LAKE_COLOURS["S"]

    text = StochasticFrozenLakeEnv(render_mode="ansi")
    text.reset(seed=0)
    assert "SFFF" in text.render().replace("\x1b[41m", "").replace("\x1b[0m", "")
    with pytest.raises(ValueError, match="render_mode"):
        StochasticFrozenLakeEnv(render_mode="human")  # gymnasium's needs pygame: not offered


def test_resolve_desc():
    assert resolve_desc("SFF,FHF,FFG") == ["SFF", "FHF", "FFG"]
    assert len(resolve_desc("8x8")) == 8
    for bad in ("9x9", "SFF,FG", "SXG", "FFG"):
        with pytest.raises(ValueError):
            resolve_desc(bad)


def test_value_iteration_matches_monte_carlo_on_4x4():
    p, horizon, episodes = 0.6, 100, 2000
    exact = optimal_success_probability("4x4", p, horizon)
    policy = optimal_policy("4x4", p, horizon)
    assert policy.shape == (horizon, 16)
    env = gym.make(FROZENLAKE_ID, p=p, one_hot=False)
    successes = 0
    for e in range(episodes):
        state, _ = env.reset(seed=7 if e == 0 else None)
        for t in range(horizon):
            state, reward, terminated, truncated, _ = env.step(int(policy[t, state]))
            if terminated or truncated:
                break
        successes += reward > 0
    sigma = np.sqrt(exact * (1 - exact) / episodes)
    assert abs(successes / episodes - exact) < 4 * sigma
    # Exact policy evaluation agrees with value iteration; random play is far worse.
    assert policy_success_probability(np.eye(4)[policy], "4x4", p, horizon) == pytest.approx(exact)
    assert policy_success_probability(np.full((16, 4), 0.25), "4x4", p, horizon) < 0.1 * exact
    assert optimal_success_probability("4x4", 1.0) == pytest.approx(1.0)
    assert optimal_success_probability("4x4", 0.6, horizon=5) < exact  # too short to be safe


def test_value_iteration_expectile_runs_from_the_weights_policy_to_the_optimum():
    """IQL's in-sample value (``expectile``): at tau 0.5 it evaluates the weights' policy, it
    rises with tau and reaches the optimum as tau -> 1; unavailable actions are never taken."""
    p, horizon = 0.6, 100
    trans, reward, terminal, start = transition_model("4x4", p)
    behaviour = np.random.default_rng(0).dirichlet(np.ones(4), size=16)
    optimum = optimal_success_probability("4x4", p, horizon)

    def start_value(tau, **kw):
        values, policy = finite_horizon_value_iteration(
            trans, reward, terminal, horizon, action_weights=behaviour, expectile=tau, **kw
        )
        return float(start @ values[horizon]), policy

    mean, _ = start_value(0.5)
    assert mean == pytest.approx(policy_success_probability(behaviour, "4x4", p, horizon))
    rising = [start_value(tau)[0] for tau in (0.5, 0.7, 0.9, 0.99, 0.99999)]
    assert rising == sorted(rising) and rising[0] < 0.5 * optimum
    assert rising[-1] == pytest.approx(optimum, abs=1e-3)
    # without a move (action 0 = left) nowhere, the policy never takes it
    available = np.ones((16, 4), dtype=bool)
    available[:, 0] = False
    _, policy = start_value(None, available=available)
    assert (policy != 0).all()


def test_empirical_model_of_a_dataset_estimates_the_true_model():
    p, rng = 0.6, np.random.default_rng(1)
    trans, reward, terminal, _ = transition_model("4x4", p)
    cells = np.repeat(np.flatnonzero(~terminal), 4 * 500)
    actions = np.tile(np.repeat(np.arange(4), 500), int((~terminal).sum()))
    cells, actions = cells[actions != 3], actions[actions != 3]  # the data never moves up
    next_cells = np.array(
        [rng.choice(16, p=trans[c, a]) for c, a in zip(cells, actions, strict=True)]
    )
    rewards = (next_cells == 15).astype(float)  # 1 on reaching the goal
    model, mean_reward, seen, frequencies = empirical_model(
        cells, actions, next_cells, rewards, 16, 4
    )
    live = ~terminal
    assert (seen[live, :3]).all() and not seen[:, 3].any() and not seen[terminal].any()
    assert np.abs(model[live, :3] - trans[live, :3]).max() < 0.1
    assert np.abs(mean_reward[live, :3] - reward[live, :3]).max() < 0.1
    assert frequencies[live] == pytest.approx(np.tile([1 / 3, 1 / 3, 1 / 3, 0], (live.sum(), 1)))
    values, policy = finite_horizon_value_iteration(
        model, mean_reward, terminal, 100, available=seen
    )
    assert (policy[:, live] != 3).all()
    # the data's own MDP is solvable near the true optimum without the unseen move
    without_up = np.where(seen[..., None], trans, 0.0)
    exact_values, _ = finite_horizon_value_iteration(
        without_up, reward, terminal, 100, available=seen
    )
    assert values[100, 0] == pytest.approx(exact_values[100, 0], abs=0.05)


# --- Tailgate -------------------------------------------------------------------------------


def test_tailgate_crash_and_time_outcomes():
    env = gym.make(TAILGATE_ID, d_mark=30)
    obs, rewards, terminated, infos = run_episode(
        env, lambda o: np.ones(1, np.float32), seed=0, options={"lead_stops": True}
    )
    assert terminated and infos[-1]["outcome"] == "crash"
    assert infos[-1]["gap"] <= 5.0 and rewards[-1] < -0.9
    assert len(rewards) < 40

    # Lead goes on, ego keeps 10 m/s: never crashes, drives 100 m = a return of 1.
    obs, rewards, terminated, infos = run_episode(
        env, lambda o: np.zeros(1, np.float32), seed=0, options={"lead_stops": False}
    )
    assert not terminated and len(rewards) == 40 and infos[-1]["outcome"] == "time"
    assert rewards.sum() == pytest.approx(1.0)
    assert obs.dtype == np.float32 and obs.shape == (41, 4)
    assert obs[0, 0] == 0.0 and obs[0, 1] == 10.0 and 10 <= obs[0, 2] <= 20


def test_tailgate_lead_stops_before_the_mark_then_goes_on():
    env = TailgateEnv(d_mark=40)
    obs, _, _, _ = run_episode(
        env, lambda o: -np.ones(1, np.float32), seed=1, options={"lead_stops": True}
    )
    lead_x, lead_v = obs[:, 2], obs[:, 3]
    stopped = np.flatnonzero(lead_v == 0.0)
    assert stopped.size > 0
    assert 58.5 <= lead_x[stopped[0]] <= 59.5  # 1 m before the 60 m mark
    assert lead_v[-1] > 0.0  # it went on
    # Shorter d_mark: a later, harder stop.
    late = TailgateEnv(d_mark=30)
    obs30, _, _, _ = run_episode(
        late, lambda o: -np.ones(1, np.float32), seed=1, options={"lead_stops": True}
    )
    assert np.diff(obs30[:, 3]).min() < np.diff(lead_v).min()


def test_tailgate_seeding_and_render():
    env = gym.make(TAILGATE_ID, render_mode="rgb_array")
    noise = np.random.default_rng(0)
    actions = noise.uniform(-1, 1, size=(40, 1)).astype(np.float32)
    runs = []
    for _ in range(2):
        it = iter(actions)
        runs.append(run_episode(env, lambda o, it=it: next(it), seed=11)[0])
    np.testing.assert_array_equal(runs[0], runs[1])
    other = run_episode(env, lambda o: np.zeros(1, np.float32), seed=12)[0]
    assert not np.array_equal(runs[0][0], other[0])
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn
    with pytest.raises(ValueError):
        TailgateEnv(d_mark=0.5)


# --- Gambling -------------------------------------------------------------------------------


def test_gambling_expectations_and_outcomes():
    env = GamblingEnv(state="step")  # the step-index-only variant
    assert env.gamble_expectation == pytest.approx(-5.0)
    assert env.expected_return(0.0) == pytest.approx(3.0)
    assert env.expected_return(0.5) == pytest.approx(-6.0)
    obs, rewards, terminated, infos = run_episode(env, lambda o: SURE, seed=0)
    assert terminated and rewards.tolist() == [1.0, 1.0, 1.0]
    assert infos[-1]["outcome"] == "success"
    np.testing.assert_array_equal(obs, np.eye(4, dtype=np.float32))
    seen = set()
    env.reset(seed=0)
    for _ in range(200):
        _, rewards, _, _ = run_episode(env, lambda o: GAMBLE)
        seen.update(rewards.tolist())
    assert seen == {5.0, -15.0}
    made = gym.make(GAMBLING_ID, steps=2, state="step")
    assert made.observation_space.shape == (3,)


def test_gambling_reveals_outcomes_and_pays_them_a_step_later():
    env = GamblingEnv(state="outcome")
    assert env.observation_space.shape == (3 + 2 + len(OUTCOMES),)
    obs, rewards, terminated, infos = run_episode(env, lambda o: SURE, seed=0)
    # step 0 pays nothing, each decision is paid on the next step, the pay-out step pays the last
    assert terminated and rewards.tolist() == [0.0, 1.0, 1.0, 1.0]
    assert infos[-1]["outcome"] == "success" and len(obs) == env.episode_length + 1 == 5
    steps, pending = obs[:, :5], obs[:, 5:]
    np.testing.assert_array_equal(steps, np.eye(5, dtype=np.float32))
    names = [OUTCOMES[i] for i in pending.argmax(1)]
    assert names == ["none", "sure", "sure", "sure", "none"] and (pending.sum(1) == 1).all()
    # a gamble's outcome is visible in the next state and its reward follows on the next step
    env.reset(seed=0)
    seen = set()
    for _ in range(100):
        obs, rewards, _, infos = run_episode(env, lambda o: GAMBLE)
        for t in range(3):
            outcome = OUTCOMES[int(obs[t + 1, 5:].argmax())]
            assert outcome in ("won", "lost") and infos[t]["gambled"]
            assert rewards[t + 1] == {"won": 5.0, "lost": -15.0}[outcome]
            seen.add(outcome)
        assert not infos[3]["gambled"]  # the pay-out step's action is ignored
    assert seen == {"won", "lost"}
    assert env.expected_return(0.0) == pytest.approx(3.0)
    check_env(GamblingEnv(steps=2, state="outcome"), skip_render_check=True)


def test_gambling_shows_the_choice_and_hides_its_result():
    env = GamblingEnv()  # state="choice" is the default
    assert env.observation_space.shape == (3 + 2 + len(CHOICES),)
    env.reset(seed=0)
    seen = set()
    for _ in range(100):
        obs, rewards, terminated, infos = run_episode(env, lambda o: GAMBLE)
        assert terminated and len(obs) == env.episode_length + 1 == 5
        pending = [CHOICES[int(row[5:].argmax())] for row in obs]
        assert pending == ["none", "gamble", "gamble", "gamble", "none"]
        assert rewards[0] == 0.0 and set(rewards[1:].tolist()) <= {5.0, -15.0}
        seen.update(rewards[1:].tolist())
    assert seen == {5.0, -15.0}  # the result is paid, just never shown
    obs, rewards, _, _ = run_episode(env, lambda o: SURE, seed=0)
    assert [CHOICES[int(row[5:].argmax())] for row in obs[1:4]] == ["sure"] * 3
    assert rewards.tolist() == [0.0, 1.0, 1.0, 1.0]
    check_env(GamblingEnv(steps=2), skip_render_check=True)
    with pytest.raises(ValueError, match="state must be one of"):
        GamblingEnv(state="hidden")


# --- outcomes -------------------------------------------------------------------------------


def test_episode_outcome_rules():
    r = np.array
    assert episode_outcome(FROZENLAKE_ID, r([0, 0, 1.0]), True) == "success"
    assert episode_outcome("FrozenLake-v1", r([0, 0.0]), True) == "failure"
    assert episode_outcome(FROZENLAKE_ID, r([0.0] * 100), False) == "timeout"
    assert episode_outcome(TAILGATE_ID, r([0.02, -0.98]), True) == "crash"
    assert episode_outcome(TAILGATE_ID, r([0.025] * 40), False) == "timeout"
    assert episode_outcome("PointMaze_UMaze-v3", r([0, 1.0, 1.0]), False) == "success"
    assert episode_outcome("PointMaze_UMazeDense-v3", r([0.3, 0.5]), False) == "timeout"
    assert episode_outcome("PointMaze_UMazeDense-v3", r([0.3, 0.7]), False) == "success"
    assert episode_outcome(GAMBLING_ID, r([5.0, -15.0, 1.0]), True) == "failure"
    assert episode_outcome("Hopper-v5", r([1.0]), True) is None
    assert episode_outcome(None, r([1.0]), True) is None


def test_outcome_rates():
    rewards = [np.array([0.1, -0.9]), np.array([0.025] * 40), np.array([0.1, -0.95])]
    rates = outcome_rates(TAILGATE_ID, rewards, np.array([True, False, True]))
    assert rates == {"crash_rate": pytest.approx(2 / 3)}
    lake = outcome_rates(FROZENLAKE_ID, [np.array([0, 1.0]), np.array([0.0])], np.array([1, 1]))
    assert lake == {"success_rate": 0.5}
    assert outcome_rates("Hopper-v5", rewards, np.ones(3, bool)) == {}
    assert outcome_rates(TAILGATE_ID, [], np.zeros(0, bool)) == {}
    with pytest.raises(ValueError):
        outcome_rates(TAILGATE_ID, rewards, np.ones(2, bool))
