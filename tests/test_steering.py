"""Ours, ``d2t2-steer`` (issue 16, docs/methods.md): the codebook, the time-aware critic and the
steering actor's choice, on tiny hand-made inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from d2t2.actors import SteeringActor
from d2t2.bundle import Bundle
from d2t2.config import ActorConfig, load_experiment
from d2t2.errors import ConfigError, ModelError
from d2t2.nn import lower_bound, spread
from d2t2.stages import PolicyStage
from d2t2.stages.guidance import build_codebook
from d2t2.stages.value import ValueStage, corl_reward_scale
from tests.batches import random_trajectories, window_batch


def test_codebook_is_the_distinct_targets_when_few_else_kmeans():
    one_hot = np.eye(5)[[0, 3, 3, 1, 0, 3]]
    codes = build_codebook(one_hot, n_codes=8)
    assert sorted(map(tuple, codes)) == sorted(map(tuple, np.eye(5)[[0, 1, 3]]))
    rng = np.random.default_rng(0)
    blobs = np.concatenate([rng.normal(c, 0.05, (200, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    centres = build_codebook(blobs, n_codes=3)
    assert len(centres) == 3
    for c in ((0, 0), (5, 0), (0, 5)):
        assert np.min(np.linalg.norm(centres - np.asarray(c), axis=1)) < 0.1


def test_corl_reward_scale_makes_the_return_range_the_horizon():
    assert corl_reward_scale(1.0, 100) == pytest.approx(100.0)
    assert corl_reward_scale(60.0, 4) == pytest.approx(4 / 60)
    assert corl_reward_scale(0.0, 10) == 1.0  # nothing to scale by


def test_time_aware_critic_sees_time_and_ends_at_the_horizon():
    stage = ValueStage(2, 2, True, hidden_dim=8, time_aware=True, horizon=5, reward_scale=10.0)
    obs = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="time-aware"):
        stage.value(obs)
    v = stage.value(obs, torch.tensor([0, 4, 5]))
    assert v[2] == 0 and v[0] != v[1]  # no time left at the horizon; t is an input
    batch = {
        "observations": obs,
        "next_observations": obs,
        "actions": torch.tensor([0, 1, 0]),
        "rewards": torch.tensor([1.0, 0.0, 0.0]),
        "terminals": torch.zeros(3),
        "timesteps": torch.tensor([0, 3, 4]),
        "truncations": torch.tensor([0.0, 1.0, 0.0]),
    }
    _, _, _, rewards, _, done = stage._unpack(batch)
    # a truncation and the last step before the horizon end it; rewards are scaled
    torch.testing.assert_close(done, torch.tensor([0.0, 1.0, 1.0]))
    torch.testing.assert_close(rewards, torch.tensor([10.0, 0.0, 0.0]))


def test_time_relabelled_critic_trains_at_every_time_of_the_horizon():
    stage = ValueStage(2, 2, True, hidden_dim=8, time_aware=True, horizon=4, time_relabel=True)
    n = 400
    batch = {
        "observations": torch.zeros(n, 2),
        "next_observations": torch.zeros(n, 2),
        "actions": torch.zeros(n, dtype=torch.long),
        "rewards": torch.zeros(n),
        "terminals": torch.zeros(n),
        "timesteps": torch.zeros(n, dtype=torch.long),  # every transition seen at t = 0
        "truncations": torch.ones(n),  # a relabelled time-limit truncation is not the end
    }
    torch.manual_seed(0)
    _, x, _, _, _, done = stage.train()._unpack(batch)
    times = torch.round(x[:, -1] * 4).long()
    assert set(times.tolist()) == {0, 1, 2, 3}
    # only the step before the horizon ends it
    torch.testing.assert_close(done, (times == 3).float())
    _, x, _, _, _, done = stage.eval()._unpack(batch)  # validation: the observed times
    assert torch.all(x[:, -1] == 0) and torch.all(done == 1)


def test_critic_q_values_are_every_critic_for_every_action_and_none_past_the_horizon():
    torch.manual_seed(0)
    stage = ValueStage(3, 4, True, hidden_dim=8, time_aware=True, horizon=5).eval()
    obs, steps = torch.randn(6, 3), torch.tensor([0, 1, 2, 3, 4, 5])
    q1, q2 = stage.critic_q_values(obs, steps)
    assert q1.shape == q2.shape == (6, 4) and not torch.equal(q1, q2)
    for a in range(4):
        actions = torch.full((6,), a)
        torch.testing.assert_close(stage.q_value(obs, actions, steps), torch.minimum(q1, q2)[:, a])
        torch.testing.assert_close(stage.critic_q_value(obs, actions, steps)[1], q2[:, a])
    assert torch.all(q1[-1] == 0) and torch.all(q2[-1] == 0)  # t = horizon: no time left
    with pytest.raises(ValueError, match="critic_q_values needs discrete actions"):
        ValueStage(3, 2, False, hidden_dim=8).critic_q_values(obs)


def test_an_ensemble_of_critics_estimates_its_lower_bound_and_spread_from_every_critic():
    torch.manual_seed(0)
    stage = ValueStage(3, 2, False, hidden_dim=8, n_critics=5).eval()
    obs, actions = torch.randn(6, 3), torch.rand(6, 2) * 2 - 1
    every = stage.critic_q_value(obs, actions)
    assert every.shape == (5, 6) and len(set(every[:, 0].tolist())) == 5
    torch.testing.assert_close(
        stage.q_value(obs, actions), every.mean(0) - every.std(0, correction=0)
    )
    # two critics: the lower bound is their minimum and the spread their difference
    pair = every[:2]
    torch.testing.assert_close(lower_bound(pair), torch.minimum(pair[0], pair[1]))
    torch.testing.assert_close(spread(pair), (pair[0] - pair[1]).abs())
    torch.testing.assert_close(lower_bound(pair), pair.mean(0) - pair.std(0, correction=0))
    torch.testing.assert_close(spread(pair), 2 * pair.std(0, correction=0))
    # every critic is trained: each one's loss reaches its weights
    rewards = torch.randn(6)
    stage.train()._q_loss(torch.zeros(6), obs, actions, rewards, torch.zeros(6)).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stage.q_net.parameters())
    with pytest.raises(ValueError, match="n_critics must be at least 2"):
        ValueStage(3, 2, False, hidden_dim=8, n_critics=1)


class _Hp(dict):
    __getattr__ = dict.__getitem__


class _Guidance:
    """Three codes (one-hot in a 3-d state space) with fixed probabilities."""

    codebook_head = True

    def __init__(
        self,
        probs,
        select="q",
        min_prob=0.05,
        action_min_prob=1.0,
        q_margin=0.0,
        twin_margin=0.0,
    ):
        self.probs = torch.tensor(probs)
        self.code_valid = torch.ones(3, dtype=torch.bool)
        self.hparams = _Hp(context_length=2)
        #: the actor's settings to run it with (the experiment's ``actor:`` section)
        self.settings = ActorConfig(select, min_prob, action_min_prob, q_margin, twin_margin)

    def codes(self):
        return torch.eye(3)

    def code_probs(self, batch):
        return self.probs.expand(batch["observations"].shape[0], -1)


class _Policy:
    """Acts the index of the code in step t's token: code k -> action k."""

    column = "guidance_code"

    def __init__(self):
        self.hparams = _Hp(
            context_length=2, obs_dim=3, action_dim=3, discrete_actions=True, n_layer=1
        )

    def predict_action(self, window):
        return window["guidance_code"][:, -1].argmax(-1)

    def action_probs(self, window):
        """Under code k: action k with 0.7, action (k + 1) % 3 with 0.25, the last 0.05."""
        k = window["guidance_code"][:, -1].argmax(-1)
        probs = torch.full((len(k), 3), 0.05)
        probs[torch.arange(len(k)), k] = 0.7
        probs[torch.arange(len(k)), (k + 1) % 3] = 0.25
        return probs


class _Value:
    """Q(s, a) = a fixed number per action; the second twin critic above the first by
    ``disagreement`` (per action, 0 by default)."""

    def __init__(self, q, disagreement=None):
        self.q = torch.tensor(q)
        self.disagreement = torch.zeros_like(self.q) if disagreement is None else disagreement
        self.disagreement = torch.as_tensor(self.disagreement, dtype=self.q.dtype)

    def q_value(self, observations, actions, timesteps=None, previous=None):
        return self.q[actions]

    def critic_q_values(self, observations, timesteps=None, previous=None):
        q = self.q.expand(len(observations), -1)
        return torch.stack([q, q + self.disagreement])


def _act(guidance, q, disagreement=None):
    value = _Value(q, disagreement)
    actor = SteeringActor(_Policy(), guidance, value, num_envs=2, settings=guidance.settings)
    actor.begin(np.ones(2, dtype=bool))
    action = actor.act(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long))
    return action.tolist(), actor


def test_steering_actor_takes_the_likely_target_whose_action_q_values_most():
    # code 0 is the most probable, code 2 makes the best action: Q decides among candidates
    action, actor = _act(_Guidance([0.6, 0.3, 0.1]), q=[0.0, 1.0, 2.0])
    assert action == [2, 2]
    torch.testing.assert_close(actor.history.columns["guidance_code"][:, -1], torch.eye(3)[[2, 2]])
    # a target g_zeta gives (almost) no probability is never a candidate, whatever its Q
    action, _ = _act(_Guidance([0.6, 0.38, 0.02]), q=[0.0, 1.0, 5.0])
    assert action == [1, 1]
    # select="argmax": the most probable code, no critic
    action, _ = _act(_Guidance([0.6, 0.3, 0.1], select="argmax"), q=[0.0, 1.0, 2.0])
    assert action == [0, 0]


def test_steering_actor_breaks_ties_towards_the_more_probable_code():
    action, actor = _act(_Guidance([0.2, 0.5, 0.3]), q=[1.0, 1.0, 1.0])
    assert action == [1, 1] and actor.chosen.tolist() == [1, 1]


def test_the_policy_proposes_and_the_critic_picks_among_plausible_actions():
    # only code 0 is a candidate; under it the policy makes action 0 (0.7) or 1 (0.25)
    guidance = _Guidance([0.97, 0.02, 0.01], action_min_prob=0.1)
    action, _ = _act(guidance, q=[0.0, 1.0, 5.0])
    assert action == [1, 1]  # action 2 (0.05 under code 0) is out of the data's support
    guidance = _Guidance([0.97, 0.02, 0.01], action_min_prob=0.3)
    action, _ = _act(guidance, q=[0.0, 1.0, 5.0])
    assert action == [0, 0]  # only the greedy action is plausible enough
    # 0: every action is a candidate - the critic's greedy action, under the most probable code
    action, actor = _act(_Guidance([0.97, 0.02, 0.01], action_min_prob=0.0), q=[0.0, 1.0, 5.0])
    assert action == [2, 2] and actor.chosen.tolist() == [0, 0]


def test_the_critic_overrides_the_policys_own_pick_only_by_more_than_q_margin():
    # among the plausible actions of the one candidate code: the critic prefers action 1 by 0.004
    q = [1.0, 1.004, 0.0]
    assert _act(_Guidance([0.97, 0.02, 0.01], action_min_prob=0.1), q)[0] == [1, 1]
    kw = dict(action_min_prob=0.1, q_margin=0.01)
    assert _act(_Guidance([0.97, 0.02, 0.01], **kw), q)[0] == [0, 0]  # a tie up to the margin
    kw["q_margin"] = 0.001
    assert _act(_Guidance([0.97, 0.02, 0.01], **kw), q)[0] == [1, 1]
    # among codes: code 2's action beats the most probable code's by 2
    action, actor = _act(_Guidance([0.6, 0.3, 0.1], q_margin=2.5), q=[0.0, 1.0, 2.0])
    assert action == [0, 0] and actor.chosen.tolist() == [0, 0]
    assert _act(_Guidance([0.6, 0.3, 0.1], q_margin=1.5), q=[0.0, 1.0, 2.0])[0] == [2, 2]


def test_the_critic_overrides_the_policys_pick_only_where_its_twin_critics_agree():
    # one candidate code; its policy's greedy action 0, the critic prefers action 2 by 1
    guidance = dict(probs=[0.97, 0.02, 0.01], action_min_prob=0.0)
    q = [1.0, 0.5, 2.0]
    assert _act(_Guidance(**guidance), q, disagreement=[0.0, 0.0, 3.0])[0] == [2, 2]
    # the twin critics disagree on action 2 by 3: its lower bound 2 - 3 is below the pick
    kw = dict(guidance, twin_margin=1.0)
    assert _act(_Guidance(**kw), q, disagreement=[0.0, 0.0, 3.0])[0] == [0, 0]
    # by 0.5 they agree enough: 2 - 0.5 > 1
    assert _act(_Guidance(**kw), q, disagreement=[0.0, 0.0, 0.5])[0] == [2, 2]
    # the pick's own band counts too: its upper bound 1 + 0.6 is above action 2's 2 - 0.5
    assert _act(_Guidance(**kw), q, disagreement=[0.6, 0.0, 0.5])[0] == [0, 0]
    assert _act(_Guidance(**kw), q, disagreement=[0.4, 0.0, 0.5])[0] == [2, 2]
    # without the margin the critic's plain argmax of min(Q_1, Q_2)
    assert _act(_Guidance(**guidance), q, disagreement=[5.0, 0.0, 3.0])[0] == [2, 2]


def _policy_losses(advantages, stats, **weighting):
    """The plain and the advantage-weighted policy's loss at every real step of the same window
    batch, with the same weights; ``advantages`` (a constant) is Q - V at every step."""
    store = random_trajectories(False, 3, 2, label_dims={"guidance": 3, "q_value": 0, "value": 0})
    store.labels["q_value"][:] = advantages
    store.labels["value"][:] = 0.0
    batch = window_batch(store, 3)
    kw = dict(conditioning="guidance", context_length=3, n_embd=8, n_layer=1, n_head=1)
    torch.manual_seed(0)
    plain = PolicyStage(3, 2, False, **kw).eval()
    weighted = PolicyStage(3, 2, False, weighting="advantage", **weighting, **kw).eval()
    weighted.load_state_dict(plain.state_dict(), strict=False)
    weighted.adv_stats.copy_(torch.tensor(stats))
    assert set(weighted.reads) == {"guidance", "q_value", "value"}
    real = batch["mask"]
    return plain.step_losses(batch)[0][real], weighted.step_losses(batch)[0][real]


def test_advantage_weighted_policy_weights_each_step_by_its_standardised_advantage():
    # A at the data's mean: weight exp(0) = 1, the plain loss
    plain, weighted = _policy_losses(0.5, [0.5, 1.0])
    torch.testing.assert_close(weighted, plain)
    # one standard deviation above it: exp(beta)
    plain, weighted = _policy_losses(1.5, [0.5, 1.0], adv_beta=2.0)
    torch.testing.assert_close(weighted, plain * np.exp(2.0))
    # far above: clipped at adv_max
    plain, weighted = _policy_losses(50.0, [0.5, 1.0], adv_max=7.0)
    torch.testing.assert_close(weighted, plain * 7.0)


def test_tailgate_ours_has_no_stage_settings_and_a_method_without_a_critic_cannot_weight():
    """issue 31: ours on Tailgate reads IQL's critic and proposes from a Gaussian head (the
    policy stage's rule for the steering actor on continuous actions); no per-d_mark setting,
    and its one actor setting is no stage's (the test below)."""
    iql = load_experiment("tailgate-iql").stages["value"].params
    for method in ("d2t2-steer-n", "d2t2-steer"):
        cfg = load_experiment(f"tailgate-{method}")
        assert cfg.method == method and cfg.stages["value"].params == iql
        assert "weighting" not in cfg.stages["policy"].params
    assert iql["expectile"] == 0.7 and iql["previous_observation"] is True
    with pytest.raises(ConfigError, match="weighting=advantage reads the value stage"):
        load_experiment("tailgate-bc", {"stages.policy.params.weighting": "advantage"})


def test_ours_per_task_actor_settings_are_tailgates_floor_pointmazes_iql_action_and_no_stages():
    """issue 30: the critics' agreement replaced FrozenLake's q_margin 0.01 and
    action_min_prob 0 (docs/methods.md); every task's ours acts with the defaults (issue 31:
    the band half the five critics' spread) but Tailgate's, whose proposals lie within 0.06
    nats of the head's mode (docs/methods.md, "The proposals' floor with averaged policies"),
    and PointMaze's, whose proposals include IQL's action pulled onto two std (docs/methods.md,
    "IQL's action among PointMaze's proposals")."""
    assert ActorConfig() == ActorConfig(action_min_prob=0.0, q_margin=0.0, twin_margin=0.5)
    own = {"tailgate": {"proposal_floor": 0.06}, "pointmaze": {"value_actor_floor": 2.0}}
    for task in ("frozenlake", "gambling", "pointmaze", "tailgate"):
        for method in ("d2t2-steer-n", "d2t2-steer"):
            cfg = load_experiment(f"{task}-{method}")
            assert cfg.stages["guidance"].params["head"] == "codebook"
            assert cfg.actor == ActorConfig(**own.get(task, {}))
    # the actor's settings are no stage's parameters: g_zeta's cache key does not hold them
    assert "q_margin" not in load_experiment("frozenlake-d2t2-steer-n").stages["guidance"].params
    with pytest.raises(ConfigError, match=r"actor\.q_margin: must be >= 0"):
        load_experiment("frozenlake-d2t2-steer-n", {"actor.q_margin": -0.1})
    with pytest.raises(ConfigError, match=r"actor\.twin_margin: must be >= 0"):
        load_experiment("frozenlake-d2t2-steer-n", {"actor.twin_margin": -1})
    with pytest.raises(ConfigError, match="q_margin"):
        load_experiment("frozenlake-d2t2-steer-n", {"stages.guidance.params.q_margin": 0.1})


def test_actor_settings_override_what_a_bundle_recorded_and_older_bundles_keep_theirs(tmp_path):
    recorded = Bundle(tmp_path, {"actor": {"q_margin": 0.01, "action_min_prob": 0.0}})
    # a section from before twin_margin acts as it did: no twin margin
    assert recorded.actor == ActorConfig(q_margin=0.01, action_min_prob=0.0, twin_margin=0.0)
    assert Bundle(tmp_path, {"actor": {}}).actor == ActorConfig(action_min_prob=0.1, twin_margin=0)
    assert recorded.actor.with_overrides({"q_margin": 0.5}).q_margin == 0.5
    with pytest.raises(ConfigError, match=r"actor\.margin: not an actor setting"):
        recorded.actor.with_overrides({"margin": 0.5})
    with pytest.raises(ConfigError, match=r"actor\.select: must be one of q, argmax"):
        recorded.actor.with_overrides({"select": "best"})
    # a bundle from before the actor: section: its guidance module's params, and where one
    # was absent what its actor did then (the greedy action only, no margin)
    older = Bundle(tmp_path, {}, legacy_actor={"select": "q", "min_prob": 0.2})
    assert older.actor == ActorConfig(min_prob=0.2, action_min_prob=1.0, twin_margin=0.0)
    # ... whose candidates started at 0.05, the default then (0.2 since issue 31)
    assert Bundle(tmp_path, {}, legacy_actor={"select": "q"}).actor.min_prob == 0.05
    with pytest.raises(ModelError, match=r"manifest.json: actor\.q_margin"):
        _ = Bundle(tmp_path, {"actor": {"q_margin": -1}}).actor
