"""The evaluation engine: window and KV-cache modes against recomputation, seeding, metrics,
files and the CLI."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from d2t2.actors import IQLActor, TransformerActor
from d2t2.bundle import load_bundle, save_bundle
from d2t2.cli import main
from d2t2.conditioning import Token
from d2t2.data.trajectories import Trajectories
from d2t2.data.windows import gather_windows
from d2t2.envs import FROZENLAKE_ID, GAMBLING_ID, TAILGATE_ID
from d2t2.envs.frozenlake import optimal_success_probability
from d2t2.envs.tasks import task_of
from d2t2.errors import ModelError
from d2t2.evaluation import evaluate_bundle, write_results
from d2t2.evaluation.metrics import compute_metrics
from d2t2.evaluation.rollout import (
    ActionAdapter,
    EpisodeRecord,
    ObservationAdapter,
    make_vector_env,
    one_thread,
    run_episodes,
)
from d2t2.stages import GuidanceStage, LatentStage, PolicyStage, ValueStage


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # Tiny tensors: a second intra-op thread only adds contention on a shared 2-core machine.
    with one_thread():
        yield


# --- a tiny env with episodes of different lengths -------------------------------------------


class VaryingEnv(gym.Env):
    """Random 3-dim states, episode length 2..9 drawn from the reset seed, reward = a_0 + s_0."""

    observation_space = spaces.Box(-3.0, 3.0, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._left = int(self.np_random.integers(2, 10))
        return self._obs(), {}

    def _obs(self):
        return self.np_random.normal(size=3).astype(np.float32)

    def step(self, action):
        self._left -= 1
        obs = self._obs()
        reward = float(np.asarray(action)[0] + obs[0])
        return obs, reward, self._left == 0, False, {}


def _spread_weights(module: torch.nn.Module, seed: int = 0) -> None:
    """Untrained GPT init gives near-constant actions; larger weights make every input matter,
    so a 1e-5 comparison actually tests something."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)


def _policy(n_layer: int, context: int = 3, conditioning: str = "rtg", **kw) -> PolicyStage:
    policy = PolicyStage(
        obs_dim=3,
        action_dim=2,
        discrete_actions=False,
        conditioning=conditioning,
        context_length=context,
        n_embd=16,
        n_layer=n_layer,
        n_head=2,
        dropout=0.0,
        max_timestep=16,
        return_scale=2.0,
        **kw,
    )
    _spread_weights(policy)
    return policy.eval()


def _actor(policy, num_envs: int, rtg_target=None, mode="auto", **modules):
    """The evaluation actor of ``policy`` with its token's modules (value / guidance / latent)."""
    token = Token(policy.conditioning, modules)
    target = rtg_target if policy.conditioning == "rtg" else None
    return TransformerActor(policy, token, num_envs, rtg_target=target, mode=mode)


def _rollout(
    policy, num_envs: int, episodes: int, seed: int = 3, target: float = 1.5, mode="cache", **kw
):
    """``kw``: the actor's value / guidance / latent modules."""
    envs = make_vector_env(VaryingEnv, num_envs)
    actor = _actor(policy, num_envs, rtg_target=target, mode=mode, **kw)
    space = VaryingEnv.observation_space
    records = run_episodes(
        envs,
        actor,
        ObservationAdapter(space, None, 3),
        ActionAdapter(VaryingEnv.action_space, False, 2),
        episodes=episodes,
        seed=seed,
    )
    envs.close()
    return records


def _recomputed(policy, rec: EpisodeRecord, target: float, last_k: int | None) -> np.ndarray:
    """DT-style reference: at every step, a full forward over the episode so far (or only its
    last ``last_k`` steps, as official DT evaluation does), no cache."""
    T = rec.length
    obs = torch.tensor(np.array(rec.observations[:T]))
    acts = torch.tensor(np.array(rec.actions))
    rewards = np.asarray(rec.rewards)
    rtg = torch.tensor(
        target - np.concatenate(([0.0], np.cumsum(rewards)[:-1])), dtype=torch.float32
    )
    out = []
    for t in range(T):
        lo = 0 if last_k is None else max(0, t + 1 - last_k)
        batch = {
            "observations": obs[lo : t + 1][None],
            "actions": acts[lo : t + 1][None],
            "returns_to_go": rtg[lo : t + 1][None],
            "timesteps": torch.arange(lo, t + 1)[None],
            "mask": torch.ones(1, t + 1 - lo, dtype=torch.bool),
        }
        out.append(policy.predict_action(batch)[0].numpy())
    return np.array(out)


def test_kv_cached_batched_rollout_equals_recomputation_across_resets_and_slides():
    """Three sub-envs, 9 episodes of 2..9 steps (context 3: the window slides), resets at
    different steps. A rolling cache reproduces a recomputation over the episode with the same
    attention band exactly; with one layer, that is also DT's recompute-the-last-K-steps."""
    target = 1.5
    policy = _policy(n_layer=2)
    records = _rollout(policy, num_envs=3, episodes=9, target=target)
    assert [r.index for r in records] == list(range(9))
    assert max(r.length for r in records) > 3  # the window slid
    for rec in records:
        ref = _recomputed(policy, rec, target, last_k=None)
        np.testing.assert_allclose(np.array(rec.actions), ref, atol=1e-5, rtol=0)
        # Until the window fills, the cache is DT's window recomputation for any depth.
        dt = _recomputed(policy, rec, target, last_k=3)
        np.testing.assert_allclose(np.array(rec.actions)[:3], dt[:3], atol=1e-5, rtol=0)

    one_layer = _policy(n_layer=1)
    for rec in _rollout(one_layer, num_envs=3, episodes=6, target=target):
        dt = _recomputed(one_layer, rec, target, last_k=3)
        np.testing.assert_allclose(np.array(rec.actions), dt, atol=1e-5, rtol=0)


def _store(records: list[EpisodeRecord], **labels: np.ndarray) -> Trajectories:
    """The recorded episodes as a flat store, so the data layer's own ``gather_windows`` builds
    the reference windows (left padded, exactly as in training)."""
    obs = np.concatenate([np.array(r.observations) for r in records])  # T+1 rows each
    last = np.cumsum([r.length + 1 for r in records]) - 1
    keep = np.ones(len(obs), dtype=bool)
    keep[last] = False
    n = int(keep.sum())
    return Trajectories(
        observations=obs[keep],
        next_observations=obs[np.flatnonzero(keep) + 1],
        actions=np.concatenate([np.array(r.actions) for r in records]).astype(np.float32),
        rewards=np.concatenate([r.rewards for r in records]).astype(np.float32),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.zeros(n, dtype=bool),
        episode_starts=np.concatenate(([0], np.cumsum([r.length for r in records]))),
        observation_space=VaryingEnv.observation_space,
        action_space=VaryingEnv.action_space,
        labels=labels,
    )


def _windows(store: Trajectories, k: int) -> dict[str, torch.Tensor]:
    """The window of length ``k`` ending at every step of ``store``, as tensors."""
    batch = gather_windows(store, np.arange(store.num_steps), k)
    return {name: torch.from_numpy(np.ascontiguousarray(x)) for name, x in batch.items()}


def _d2t2_modules(conditioning: str):
    """(policy kwargs, actor modules) for a method with a 2-layer guidance model of another
    context length than the policy's (the two share one history)."""
    if conditioning == "rtg":
        return {}, {}
    if conditioning in ("value", "value-previous"):
        reads_previous = conditioning == "value-previous"
        value = ValueStage(
            3, 2, False, hidden_dim=8, n_hidden=1, previous_observation=reads_previous
        )
        _spread_weights(value, 4)
        return {"conditioning_column": "q_value"}, {"value": value.eval()}
    guidance = GuidanceStage(
        3, context_length=4, n_embd=16, n_layer=2, n_head=2, dropout=0.0, max_timestep=16
    )
    _spread_weights(guidance, 5)
    modules = {"guidance": guidance.eval()}
    if conditioning == "guidance":
        return {}, modules
    latent = LatentStage(3, latent_dim=2, hidden_dim=8, n_hidden=1)
    _spread_weights(latent, 6)
    modules["latent"] = latent.eval()
    return {"cond_dim": 2, "conditioning_column": "latent"}, modules


@pytest.mark.parametrize("conditioning", ["rtg", "value", "value-previous", "guidance", "latent"])
def test_window_mode_equals_recomputing_the_last_k_steps_across_resets(conditioning):
    """Window mode (2-layer policy, 2-layer guidance model for D2T2) on three sub-envs,
    episodes of 2..9 steps with K = 3: every action (and G_t) equals the stage's window API over
    ``gather_windows`` of the recorded trajectory, where the cache, once the window has slid,
    does not."""
    target = 1.5
    kw, modules = _d2t2_modules(conditioning)
    # "value-previous": VDT whose critic reads s_{t-1} too, fed as in the data
    reads_previous = conditioning == "value-previous"
    conditioning = "value" if reads_previous else conditioning
    policy = _policy(n_layer=2, conditioning=conditioning, **kw)
    records = _rollout(policy, 3, 9, target=target, mode="window", **modules)
    assert max(r.length for r in records) > 4  # both windows slid
    store = _store(records)
    if conditioning == "rtg":
        fed = target - np.concatenate(
            [np.concatenate(([0.0], np.cumsum(r.rewards)[:-1])) for r in records]
        )
    elif conditioning == "value":
        previous = torch.from_numpy(store.previous_observations) if reads_previous else None
        fed = modules["value"].value(torch.from_numpy(store.observations), None, previous).numpy()
    else:
        guidance = modules["guidance"].predict_guidance(_windows(store, 4)).numpy()
        recorded = np.concatenate([np.array(r.guidance) for r in records])
        np.testing.assert_allclose(recorded, guidance, atol=1e-5, rtol=0)
        fed = guidance
        if conditioning == "latent":
            fed = modules["latent"].encode(torch.from_numpy(guidance)).numpy()
    store = store.with_labels(**{policy.column: fed.astype(np.float32)})
    expected = policy.predict_action(_windows(store, 3)).numpy()
    actions = np.concatenate([np.array(r.actions) for r in records])
    np.testing.assert_allclose(actions, expected, atol=1e-5, rtol=0)

    # Same seeds, same states (VaryingEnv ignores the actions): the cache departs from it.
    cached = _rollout(policy, 3, 9, target=target, mode="cache", **modules)
    gap = np.abs(np.concatenate([np.array(r.actions) for r in cached]) - actions).max()
    assert gap > 1e-3


def test_auto_mode_is_window_for_deeper_models_else_cache():
    one, two = _policy(n_layer=1), _policy(n_layer=2)
    assert _actor(two, 2, rtg_target=1.0).mode == "window"
    assert _actor(one, 2, rtg_target=1.0).mode == "cache"
    assert _actor(one, 2, rtg_target=1.0, mode="window").mode == "window"
    assert _actor(two, 2, rtg_target=1.0, mode="cache").mode == "cache"
    guided = _policy(n_layer=1, conditioning="guidance")
    _, deep = _d2t2_modules("guidance")
    assert _actor(guided, 2, **deep).mode == "window"  # the guidance model is deep
    with pytest.raises(Exception, match="evaluation mode"):
        _actor(one, 2, rtg_target=1.0, mode="exact")


def test_same_seed_same_episodes_and_independent_of_num_envs():
    policy = _policy(n_layer=2)
    a = _rollout(policy, num_envs=3, episodes=7, seed=11)
    b = _rollout(policy, num_envs=3, episodes=7, seed=11)
    c = _rollout(policy, num_envs=1, episodes=7, seed=11)
    d = _rollout(policy, num_envs=4, episodes=7, seed=12)
    key = [(r.seed, r.length, r.total) for r in a]
    assert key == [(r.seed, r.length, r.total) for r in b]
    assert [r.seed for r in a] == [r.seed for r in c]
    assert [r.length for r in a] == [r.length for r in c]
    np.testing.assert_allclose([r.total for r in a], [r.total for r in c], atol=1e-5)
    assert [r.seed for r in d] != [r.seed for r in a]
    assert len(d) == 7  # more envs than needed at the end: still exactly 7 recorded


# --- adapters ----------------------------------------------------------------------------------


def test_observation_adapter_reorders_dict_keys_and_one_hots_discrete():
    space = spaces.Dict({"b": spaces.Box(-1, 1, (2,)), "a": spaces.Discrete(3)})
    layout = {"a": [0, 3], "b": [3, 5]}  # the bundle's order differs from the env's
    adapter = ObservationAdapter(space, layout, 5)
    flat = adapter({"b": np.array([[0.1, 0.2], [0.3, 0.4]]), "a": np.array([2, 0])})
    np.testing.assert_allclose(flat, [[0, 0, 1, 0.1, 0.2], [1, 0, 0, 0.3, 0.4]], rtol=1e-6)
    with pytest.raises(Exception, match="do not match"):
        ObservationAdapter(space, {"a": [0, 3], "c": [3, 5]}, 5)


def test_action_adapter_rescales_to_box_bounds_and_checks_the_space():
    adapter = ActionAdapter(spaces.Box(np.array([0.0, -2.0]), np.array([2.0, 2.0])), False, 2)
    out = adapter(torch.tensor([[-1.0, 0.5], [1.0, -1.0]]))
    np.testing.assert_allclose(out, [[0.0, 1.0], [2.0, -2.0]])
    assert ActionAdapter(spaces.Discrete(3), True, 3)(torch.tensor([2, 0])).tolist() == [2, 0]
    with pytest.raises(Exception, match="does not fit"):
        ActionAdapter(spaces.Discrete(3), True, 4)


# --- metrics -----------------------------------------------------------------------------------


def _rec(rewards, terminated):
    return EpisodeRecord(0, 0, rewards=list(rewards), terminated=terminated)


def test_metrics_return_se_normalised_and_rates():
    recs = [_rec([1.0, 1.0], True), _rec([0.0, 0.0, 0.0], True), _rec([0.0], False)]
    m = compute_metrics(FROZENLAKE_ID, recs, ref_min=0.0, ref_max=0.5, optimal_success=0.5)
    assert m["return_mean"] == pytest.approx(2 / 3)
    assert m["return_se"] == pytest.approx(np.std([2, 0, 0], ddof=1) / math.sqrt(3))
    assert m["length_mean"] == pytest.approx(2.0)
    assert m["normalized_score_mean"] == pytest.approx(100 * (2 / 3) / 0.5)
    assert m["success_rate"] == pytest.approx(1 / 3)
    assert m["pct_optimal"] == pytest.approx(100 * (1 / 3) / 0.5)
    tail = compute_metrics(TAILGATE_ID, [_rec([-1.0], True), _rec([0.5] * 40, False)])
    assert tail["crash_rate"] == 0.5 and "normalized_score_mean" not in tail
    # the standard error of one episode is undefined, as everywhere (metrics.mean_se)
    assert math.isnan(compute_metrics(TAILGATE_ID, [_rec([1.0], False)])["return_se"])


def test_frozenlake_optimum_is_value_iteration_for_the_env_map_and_p():
    env = gym.make(FROZENLAKE_ID, p=0.8, map_name="4x4")
    lake = task_of(FROZENLAKE_ID)
    assert lake.optimum(env) == pytest.approx(optimal_success_probability("4x4", 0.8, 100))
    assert lake.facts(env)["frozenlake_map"][0] == "SFFF"
    assert task_of(GAMBLING_ID).optimum(gym.make(GAMBLING_ID)) is None
    assert lake.optimum(gym.make("FrozenLake-v1")) is None  # gymnasium's: no known p


# --- whole bundles -----------------------------------------------------------------------------


def _manifest(method, env_id, env_kwargs, obs_dim, return_max=1.0, rtg_targets=()):
    return {
        "experiment": f"test-{method}",
        "method": method,
        "env": {"id": env_id, "kwargs": env_kwargs, "max_episode_steps": None},
        "obs_layout": {"observation": [0, obs_dim]},
        "dataset": {"ref_min_score": 0.0, "ref_max_score": 1.0, "return_max": return_max},
        "config": {
            "evaluation": {
                "episodes": 3,
                "num_envs": 2,
                "seed": 5,
                "rtg_targets": list(rtg_targets),
            }
        },
    }


@pytest.fixture(scope="module")
def tailgate_dt(tmp_path_factory):
    policy = PolicyStage(
        4,
        1,
        False,
        conditioning="rtg",
        context_length=4,
        n_embd=16,
        n_layer=2,
        n_head=2,
        dropout=0.0,
        max_timestep=41,
        return_scale=1.0,
    )
    _spread_weights(policy, seed=1)
    path = tmp_path_factory.mktemp("b") / "tailgate-dt"
    return save_bundle(path, {"policy": policy}, _manifest("dt", TAILGATE_ID, {}, 4, 0.9))


@pytest.fixture(scope="module")
def frozenlake_d2t2n(tmp_path_factory):
    common = {
        "context_length": 3,
        "n_embd": 16,
        "n_layer": 1,
        "n_head": 2,
        "dropout": 0.0,
        "max_timestep": 101,
    }
    guidance = GuidanceStage(16, **common)
    policy = PolicyStage(16, 4, True, conditioning="guidance", **common)
    _spread_weights(guidance, 2)
    _spread_weights(policy, 3)
    manifest = _manifest("d2t2-n", FROZENLAKE_ID, {"p": 0.6, "map_name": "4x4"}, 16)
    path = tmp_path_factory.mktemp("b") / "frozenlake"
    return save_bundle(path, {"guidance": guidance, "policy": policy}, manifest)


def test_dt_m_uses_the_dataset_top_return_and_dt_t_the_best_of_the_grid(tailgate_dt):
    m = evaluate_bundle(tailgate_dt, episodes=3, num_envs=2, seed=1, progress=False)
    assert m.config["conditioning"]["mode"] == "dt(m)"
    assert m.metrics["rtg_target"] == pytest.approx(0.9)
    t = evaluate_bundle(
        tailgate_dt, episodes=3, num_envs=2, seed=1, rtg_grid=[0.9, -5.0, 5.0], progress=False
    )
    assert [g["target"] for g in t.grid] == [0.9, -5.0, 5.0]
    best = max(t.grid, key=lambda g: g["return_mean"])
    assert t.metrics["rtg_target"] == best["target"]
    assert t.metrics["return_mean"] == pytest.approx(best["return_mean"])
    assert t.grid[0]["return_mean"] == pytest.approx(m.metrics["return_mean"])  # same seeds
    assert t.config_hash != m.config_hash


def test_mode_is_resolved_into_the_config_and_its_hash(tailgate_dt, frozenlake_d2t2n):
    kw = {"episodes": 2, "num_envs": 2, "seed": 1, "progress": False}
    auto = evaluate_bundle(tailgate_dt, **kw)  # a 2-layer policy
    assert auto.config["mode"] == "window"
    assert evaluate_bundle(tailgate_dt, mode="window", **kw).config_hash == auto.config_hash
    cache = evaluate_bundle(tailgate_dt, mode="cache", **kw)
    assert cache.config["mode"] == "cache" and cache.config_hash != auto.config_hash
    assert evaluate_bundle(frozenlake_d2t2n, **kw).config["mode"] == "cache"  # 1 layer each


def test_evaluate_bundle_is_reproducible_and_writes_files(tailgate_dt, tmp_path):
    a = evaluate_bundle(tailgate_dt, episodes=5, num_envs=2, seed=7, progress=False)
    b = evaluate_bundle(load_bundle(tailgate_dt), episodes=5, num_envs=2, seed=7, progress=False)
    assert a.episodes == b.episodes and a.metrics == b.metrics and a.config_hash == b.config_hash
    assert len(a.episodes) == 5 and {"seed", "return", "length", "outcome"} <= set(a.episodes[0])
    assert {e["outcome"] for e in a.episodes} <= {"crash", "timeout"}
    files = write_results(a, tmp_path / "out")
    assert {"metrics", "episodes", "episodes_csv", "plot_returns", "plot_tailgate"} <= set(files)
    assert json.loads(files["metrics"].read_text())["config_hash"] == a.config_hash
    assert files["episodes_csv"].read_text().splitlines()[0].startswith("episode,seed,return")
    assert files["plot_tailgate"].read_bytes()[:4] == b"\x89PNG"


def test_frozenlake_d2t2n_metrics_and_guidance_plots(frozenlake_d2t2n, tmp_path):
    r = evaluate_bundle(frozenlake_d2t2n, episodes=4, num_envs=3, seed=0, progress=False)
    assert r.metrics["optimal_success"] == pytest.approx(optimal_success_probability("4x4", 0.6))
    assert r.metrics["pct_optimal"] == pytest.approx(
        100 * r.metrics["success_rate"] / r.metrics["optimal_success"]
    )
    assert all(len(t["guidance"]) == e["length"] for t, e in zip(r.traces, r.episodes, strict=True))
    files = write_results(r, tmp_path)
    assert {"plot_visits", "plot_guidance"} <= set(files)


# --- the command line --------------------------------------------------------------------------


def test_cli_evaluate_json_and_bad_inputs(frozenlake_d2t2n, tmp_path, capsys):
    assert (
        main(
            [
                "evaluate",
                str(frozenlake_d2t2n),
                "--episodes",
                "2",
                "--no-progress",
                "--no-plots",
                "--out",
                str(tmp_path / "o"),
                "--mode",
                "window",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["config"]["episodes"] == 2 and summary["config"]["seed"] == 5  # from manifest
    assert summary["config"]["mode"] == "window"
    assert "return_mean" in summary["metrics"]

    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "model.pkl").write_bytes(b"x")
    cases = [
        [str(tmp_path / "missing")],
        [str(tmp_path / "o")],  # a folder, but not a bundle
        [str(pickled)],
        [str(frozenlake_d2t2n), "--env", "NoSuchEnv-v0"],
        [str(frozenlake_d2t2n), "--env", TAILGATE_ID],  # wrong observation size
    ]
    for extra in cases:
        assert main(["evaluate", *extra, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("d2t2: error:") and "\n" not in err and "Traceback" not in err


def test_iql_actor_reads_the_previous_observation_as_the_data_across_resets():
    """An IQL actor whose value stage reads s_{t-1}: on three sub-envs with episodes of 2..9
    steps, every action equals the stage's on the recorded states and
    ``Trajectories.previous_observations`` (s_t itself at each episode's first step)."""
    value = ValueStage(3, 2, False, hidden_dim=8, n_hidden=1, previous_observation=True)
    _spread_weights(value, 4)
    value.eval()
    records = run_episodes(
        make_vector_env(VaryingEnv, 3),
        IQLActor(value),
        ObservationAdapter(VaryingEnv.observation_space, None, 3),
        ActionAdapter(VaryingEnv.action_space, False, 2),
        episodes=9,
        seed=3,
    )
    store = _store(records)
    expected = value.act(
        torch.from_numpy(store.observations), torch.from_numpy(store.previous_observations)
    ).numpy()
    markov = value.act(
        torch.from_numpy(store.observations), torch.from_numpy(store.observations)
    ).numpy()
    actions = np.concatenate([np.array(r.actions) for r in records])
    np.testing.assert_allclose(actions, expected, atol=1e-5, rtol=0)
    assert np.abs(actions - markov).max() > 1e-3  # the previous observation mattered


def test_iql_bundle_acts_with_its_actor(tmp_path):
    # the step-only gambling variant: 3 decisions, observations one-hot over 4 steps
    kwargs = {"state": "step"}
    value = ValueStage(4, 2, True, hidden_dim=8, n_hidden=1)
    path = save_bundle(tmp_path / "iql", {"value": value}, _manifest("iql", GAMBLING_ID, kwargs, 4))
    r = evaluate_bundle(path, episodes=3, num_envs=2, progress=False)
    assert r.config["conditioning"] == {"kind": "actor"}
    assert [e["length"] for e in r.episodes] == [3, 3, 3]


def test_cli_evaluate_resolves_mlflow_uris_through_tracking(frozenlake_d2t2n, monkeypatch, capsys):
    import d2t2.tracking

    asked = []
    monkeypatch.setattr(
        d2t2.tracking, "download_model", lambda uri: asked.append(uri) or frozenlake_d2t2n
    )
    assert (
        main(["evaluate", "models:/frozenlake@prod", "--no-progress", "--no-plots", "--json"]) == 0
    )
    assert asked == ["models:/frozenlake@prod"]
    assert (
        json.loads(capsys.readouterr().out.splitlines()[-1])["model"] == "models:/frozenlake@prod"
    )


def _tampered_copy(bundle, tmp_path, edit):
    import shutil

    copy = tmp_path / "tampered"
    shutil.copytree(bundle, copy)
    edit(copy)
    return copy


def test_a_manifest_size_beyond_its_weights_is_refused_before_allocating(tailgate_dt, tmp_path):
    def huge_horizon(folder):
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["modules"]["policy"]["hparams"]["max_timestep"] = 40_000_000  # ~5 GB of fp32
        (folder / "manifest.json").write_text(json.dumps(manifest))

    with pytest.raises(ModelError, match=r"do not match the manifest's sizes .*40000000"):
        load_bundle(_tampered_copy(tailgate_dt, tmp_path, huge_horizon))


def test_non_finite_weights_are_refused_at_load(tailgate_dt, tmp_path):
    from safetensors.torch import load_file, save_file

    def poison(folder):
        state = load_file(folder / "policy.safetensors")
        name = next(k for k, t in state.items() if t.is_floating_point())
        state[name] = state[name].clone().fill_(float("nan"))
        save_file(state, folder / "policy.safetensors")

    with pytest.raises(ModelError, match="non-finite weights"):
        load_bundle(_tampered_copy(tailgate_dt, tmp_path, poison))
