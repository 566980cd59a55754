"""The conditioning token agrees between training, rollouts and serving (d2t2.conditioning).

Dataset episodes are replayed through the evaluation engine's actor (its observations, with the
dataset's actions and rewards fed back) and through the serving path (every prefix of an
episode as a history); at every step the token each path computes must equal the label column
the method's record names as its evaluation column - for the methods whose training column is
that same column (BC, DT at each episode's own return, D2T2-n, D2T2), this is the check that the
policy sees at evaluation exactly the token it was trained on.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from d2t2.actors import History, make_actor, policy_inputs, predict_actions
from d2t2.bundle import load_bundle
from d2t2.data import load_trajectories
from d2t2.methods import METHODS
from d2t2.pipeline import run_pipeline

TOKENED = [
    m
    for m, rec in METHODS.items()
    if rec.token not in (None, "none") and rec.actor == "transformer"
]
EPISODES = 6  # replayed per method; Tailgate's are up to 40 steps against a 5-step context
#: one xdist worker for the module (pyproject's ``--dist loadgroup``), so that both tests of a
#: method find its pipeline in the module's stage cache instead of training it again
pytestmark = pytest.mark.xdist_group("conditioning")


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return tmp_path_factory.mktemp("conditioning-home")


def _train(method: str, home):
    record = METHODS[method]
    experiment = "tailgate-d2t2" if record.diagnostic else f"tailgate-{method}"
    overrides = {"method": method} if record.diagnostic else {}
    return run_pipeline(
        experiment, overrides, smoke=True, home=home, progress=False, evaluate=False, register=False
    )


def _store_with_labels(result):
    """The dataset with the label columns the policy was trained beside (none for DT and BC,
    whose policy is the only stage)."""
    store = load_trajectories(result.dataset_id)
    saved_path = result.stages["policy"].directory / "input_labels.npz"
    if not saved_path.is_file():
        return store
    with np.load(saved_path) as saved:
        return store.with_labels(**{name: saved[name] for name in saved.files})


def _replay_through_actor(bundle, store, episodes, kind: str, mode: str):
    """Step the evaluation actor along the episodes (one per row), feeding the dataset's actions
    and rewards back; per episode, the token it fed the policy and the action it chose at each
    step."""
    starts, lengths = store.episode_starts[episodes], store.episode_lengths[episodes]
    returns = store.episode_returns()[episodes]
    actor = make_actor(bundle, len(episodes), rtg_target=0.0, mode=mode)
    actor.begin(np.ones(len(episodes), bool))
    if kind == "rtg":
        actor.rtg = torch.tensor(returns, dtype=torch.float32)  # each episode's own return
    fed = []
    if actor.cache is not None:  # the cache path hands the token to policy.observe
        observe = actor.policy.observe

        def spy(cache, obs, steps, conditioning=None):
            fed.append(None if conditioning is None else conditioning.clone())
            return observe(cache, obs, steps, conditioning)

        actor.policy.observe = spy
    tokens, chosen = [[] for _ in episodes], [[] for _ in episodes]
    try:
        with torch.inference_mode():
            for t in range(int(lengths.max())):
                rows = starts + np.minimum(t, lengths - 1)
                obs = torch.from_numpy(store.observations[rows])
                steps = torch.full((len(episodes),), t, dtype=torch.int64)
                action = actor.act(obs, steps).numpy()
                if actor.cache is not None:
                    current = None if fed[-1] is None else fed[-1].numpy()
                elif actor.history.column is not None:
                    current = actor.history.columns[actor.history.column][:, -1].numpy()
                else:
                    current = None
                for i in np.flatnonzero(t < lengths):
                    chosen[i].append(action[i])
                    if current is not None:
                        tokens[i].append(current[i])
                actor.record(torch.from_numpy(store.actions[rows]), steps, store.rewards[rows])
    finally:
        if actor.cache is not None:
            del actor.policy.observe
    return [np.stack(x) if x else None for x in tokens], [np.stack(x) for x in chosen]


def _replay_through_serving(bundle, store, episode: int, column: str, kind: str) -> np.ndarray:
    a, n = store.episode_starts[episode], store.episode_lengths[episode]
    histories = [
        History(
            store.observations[a : a + t + 1],
            store.actions[a : a + t],
            store.rewards[a : a + t],
        )
        for t in range(n)
    ]
    target = float(store.episode_returns()[episode]) if kind == "rtg" else None
    return policy_inputs(bundle, histories, rtg_target=target)[column][:, -1]


def _evaluation_column(record, store) -> np.ndarray | None:
    if record.token == "rtg":
        return store.returns_to_go()
    return None if record.evaluation_column is None else store.labels[record.evaluation_column]


@pytest.mark.parametrize("method", TOKENED)
def test_evaluation_token_reproduces_its_column_on_replayed_episodes(method, home):
    record = METHODS[method]
    result = _train(method, home)
    bundle = load_bundle(result.bundle_path)
    policy = bundle.modules["policy"]
    # the window the bundle evaluates with is the one the policy was trained with
    assert bundle.manifest["context_length"] == result.config.data.context_length
    assert int(policy.hparams.context_length) == result.config.data.context_length
    assert policy.column == record.training_column
    store = _store_with_labels(result)
    expected_column = _evaluation_column(record, store)
    episodes = np.arange(min(EPISODES, store.num_episodes))
    rollout, _ = _replay_through_actor(bundle, store, episodes, record.token, "auto")
    for e in episodes:
        a, n = store.episode_starts[e], store.episode_lengths[e]
        expected = expected_column[a : a + n]
        np.testing.assert_allclose(rollout[e], expected, rtol=1e-4, atol=1e-4)
        served = _replay_through_serving(bundle, store, int(e), policy.column, record.token)
        np.testing.assert_allclose(served, expected, rtol=1e-4, atol=1e-4)
    if record.tokens_agree:
        # ... and so the policy is evaluated on the very column it was trained on
        assert record.training_column == record.evaluation_column


def test_vdt_in_cache_mode_feeds_the_value_its_critic_gave_the_data(home):
    """Tailgate's critic reads the last step too (previous_observation): stepped on KV caches,
    where no window holds s_{t-1}, VDT's token must still be V(s_t) after s_{t-1} as in the
    data (s_t itself at an episode's first step)."""
    record = METHODS["vdt"]
    result = _train("vdt", home)
    bundle = load_bundle(result.bundle_path)
    assert bundle.modules["value"].reads_previous
    store = _store_with_labels(result)
    episodes = np.arange(min(EPISODES, store.num_episodes))
    rollout, _ = _replay_through_actor(bundle, store, episodes, record.token, "cache")
    expected_column = _evaluation_column(record, store)
    for e in episodes:
        a, n = store.episode_starts[e], store.episode_lengths[e]
        np.testing.assert_allclose(rollout[e], expected_column[a : a + n], rtol=1e-4, atol=1e-4)


def test_served_iql_actions_read_the_previous_observation_as_the_data(home):
    """Serving IQL on Tailgate (a critic that reads s_{t-1}): the action for every prefix of an
    episode is the actor's on the data's state after the data's previous one."""
    result = _train("iql", home)
    bundle = load_bundle(result.bundle_path)
    value = bundle.modules["value"]
    assert value.reads_previous
    store = load_trajectories(result.dataset_id)
    a, n = store.episode_starts[0], store.episode_lengths[0]
    histories = [
        History(
            store.observations[a : a + t + 1], store.actions[a : a + t], store.rewards[a : a + t]
        )
        for t in range(n)
    ]
    expected = value.act(
        torch.from_numpy(store.observations[a : a + n]),
        torch.from_numpy(store.previous_observations[a : a + n]),
    ).numpy()
    np.testing.assert_allclose(predict_actions(bundle, histories), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", [m for m, rec in METHODS.items() if rec.actor == "transformer"])
def test_the_default_mode_acts_as_the_training_time_forward_on_replayed_episodes(method, home):
    """The actions the evaluation engine takes by default along dataset episodes are the
    policy's training-time predictions: its forward over each step's K-step window, with the
    evaluation token in its conditioning column."""
    from d2t2.conditioning import window_tensors
    from d2t2.data.windows import gather_windows

    record = METHODS[method]
    result = _train(method, home)
    bundle = load_bundle(result.bundle_path)
    policy = bundle.modules["policy"]
    store = _store_with_labels(result)
    columns: tuple[str, ...] = ()
    if policy.column is not None:
        store = store.with_labels(**{policy.column: _evaluation_column(record, store)})
        columns = (policy.column,)
    episodes = np.arange(min(EPISODES, store.num_episodes))
    _, actions = _replay_through_actor(bundle, store, episodes, record.token, "auto")
    for e in episodes:
        a, n = store.episode_starts[e], store.episode_lengths[e]
        windows = gather_windows(
            store, np.arange(a, a + n), int(policy.hparams.context_length), columns
        )
        with torch.no_grad():
            expected = policy.predict_action(window_tensors(windows)).numpy()
        np.testing.assert_allclose(actions[e], expected, rtol=1e-4, atol=1e-4)
