"""Issue 31: continuous actions scaled to [-1, 1] from the dataset's bounds, and ours'
propose-then-pick actor on them (SteeringActor with a Gaussian head)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from d2t2.actors import SteeringActor
from d2t2.actors.steering import proposal_offsets
from d2t2.config import ActorConfig, load_experiment
from d2t2.errors import ConfigError
from d2t2.stages import PolicyStage
from d2t2.stages.common import ActionScaling, action_bounds
from d2t2.stages.value import ValueStage
from tests.batches import random_trajectories, window_batch


def test_action_bounds_are_the_spaces_where_finite_else_the_datas_range():
    actions = np.array([[0.5, -3.0, 7.0], [1.5, 2.0, 7.0]])
    low, high = action_bounds([-2.0, -np.inf, -np.inf], [2.0, np.inf, np.inf], actions)
    # a column without a range is widened to 2 around its value rather than divided by 0
    assert low == [-2.0, -3.0, 6.0] and high == [2.0, 2.0, 8.0]


def test_action_scaling_maps_the_bounds_to_plus_minus_one_and_back():
    scaling = ActionScaling(2, [0.0, -4.0], [10.0, 4.0])
    raw = torch.tensor([[0.0, -4.0], [10.0, 4.0], [5.0, 1.0]])
    torch.testing.assert_close(
        scaling.normalize(raw), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.25]])
    )
    torch.testing.assert_close(scaling.denormalize(scaling.normalize(raw)), raw)
    assert ActionScaling(2).normalize(raw) is raw  # no bounds: as they are (older stages)
    assert "center" not in scaling.state_dict()  # the bounds live in the hyperparameters


def _scaled_store(center: float, half_width: float):
    store = random_trajectories(discrete=False, action_dim=1, n_episodes=6, length=6, seed=1)
    first = store.observations[:, :1]
    shape = np.tanh((first - first.mean()) / first.std())
    return dataclasses.replace(store, actions=(center + half_width * shape).astype(np.float32))


def test_a_policy_on_actions_outside_minus_one_one_learns_them_in_the_datasets_units():
    """The tanh head covers [-1, 1]; on actions in [7, 13] (a state's function) it is trained
    on the scaled actions and acts in the dataset's units."""
    torch.manual_seed(0)
    store = _scaled_store(10.0, 3.0)
    batch = window_batch(store, 2)
    hp = dict(obs_dim=3, action_dim=1, discrete_actions=False, conditioning="none")
    hp.update(context_length=2, n_embd=32, n_layer=1, n_head=1, dropout=0.0, max_timestep=10)
    policy = PolicyStage(**hp, action_low=[7.0], action_high=[13.0])
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(300):
        per_step, _ = policy.step_losses(batch)
        loss = per_step[batch["mask"]].mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    predicted = policy.predict_action(batch)
    target = batch["actions"][:, -1]
    assert predicted.min() >= 7.0 and predicted.max() <= 13.0
    assert float((predicted - target).abs().mean()) < 0.5  # of a range of 6
    # the same data without the bounds: a tanh head cannot leave [-1, 1]
    unscaled = PolicyStage(**hp)
    assert float(unscaled.predict_action(batch).abs().max()) <= 1.0


def test_mse_std_trains_the_mean_as_squared_error_does_and_the_std_by_likelihood():
    """``action_loss="mse_std"``: the mean's gradient is the squared error's whatever the std
    (the NLL's would be scaled by 1/std^2 per step), and only the std head sees the likelihood."""
    torch.manual_seed(0)
    store = _scaled_store(0.0, 0.8)
    batch = window_batch(store, 2)
    hp = dict(obs_dim=3, action_dim=1, discrete_actions=False, conditioning="none")
    hp.update(context_length=2, n_embd=16, n_layer=1, n_head=1, dropout=0.0, max_timestep=10)
    split = PolicyStage(**hp, action_loss="mse_std")
    plain = PolicyStage(**hp, action_loss="mse")
    plain.load_state_dict(split.state_dict(), strict=False)  # the same trunk and mean head
    grads = {}
    for name, policy in (("mse_std", split), ("mse", plain)):
        per_step, _ = policy.step_losses(batch)
        per_step[batch["mask"]].mean().backward()
        grads[name] = policy.action_head.weight.grad.clone()
    torch.testing.assert_close(grads["mse_std"], grads["mse"])
    assert split.log_std_head.weight.grad.abs().sum() > 0
    assert split.stochastic and not plain.stochastic


def test_the_critic_and_iqls_actor_read_and_act_in_the_datasets_units():
    value = ValueStage(3, 1, False, action_low=[7.0], action_high=[13.0])
    obs, actions = torch.randn(5, 3), torch.tensor([[7.0], [8.5], [10.0], [11.0], [13.0]])
    x = value._critic_input(value._state(obs, None), None)
    expected = value.q_target(x, (actions - 10.0) / 3.0)
    torch.testing.assert_close(value.q_value(obs, actions), expected)
    acted = value.act(obs)
    assert acted.min() >= 7.0 and acted.max() <= 13.0


def test_proposal_offsets_are_fixed_within_the_floor_and_start_at_the_mean():
    offsets = proposal_offsets(16, 3, 2.0)
    assert offsets.shape == (17, 3) and offsets[0].abs().sum() == 0
    assert float((0.5 * (offsets**2).sum(-1)).max()) <= 2.0 + 1e-5
    torch.testing.assert_close(offsets, proposal_offsets(16, 3, 2.0))  # no random state
    assert proposal_offsets(0, 3, 2.0).shape == (1, 3)
    wide = proposal_offsets(64, 40, 0.5)  # 40 dimensions: directions, not rejections
    assert wide.shape == (65, 40)


class _Hp(dict):
    __getattr__ = dict.__getitem__


class _Guidance:
    """Two codes in a 2-d state space; code 0 the most probable."""

    codebook_head = True

    def __init__(self, probs=(0.7, 0.3)):
        self.probs = torch.tensor(probs)
        self.code_valid = torch.ones(2, dtype=torch.bool)
        self.hparams = _Hp(context_length=2)

    def codes(self):
        return torch.eye(2)

    def code_probs(self, batch):
        return self.probs.expand(batch["observations"].shape[0], -1)


class _GaussianPolicy:
    """One action dimension in [0, 4] (scaled from [-1, 1]); under code k the head's mean is
    -0.5 + k (scaled) with std 0.2."""

    column = "guidance_code"
    stochastic = True

    def __init__(self):
        self.hparams = _Hp(
            context_length=2, obs_dim=2, action_dim=1, discrete_actions=False, n_layer=1
        )
        self.action_scaling = ActionScaling(1, [0.0], [4.0])

    def action_gaussian(self, window):
        k = window["guidance_code"][:, -1].argmax(-1).float()
        return (-0.5 + k)[:, None], torch.full((len(k), 1), 0.2)

    def predict_action(self, window):
        return self.action_scaling.denormalize(self.action_gaussian(window)[0])


class _PeakedValue:
    """Q(s, a) = -(a - peak)^2; the second twin critic above the first by ``disagreement``
    per unit away from 1.0 (code 0's mean), below 2."""

    def __init__(self, peak, disagreement=0.0):
        self.peak, self.disagreement = peak, disagreement

    def critic_q_value(self, observations, actions, timesteps=None, previous=None):
        q = -((actions[:, 0] - self.peak) ** 2)
        away = (actions[:, 0] - 1.0).abs() * (actions[:, 0] < 2.0)
        return torch.stack([q, q + self.disagreement * away])

    def q_value(self, observations, actions, timesteps=None, previous=None):
        return self.critic_q_value(observations, actions).min(0).values


class _PeakedValueWithActor(_PeakedValue):
    """:class:`_PeakedValue` whose own (IQL) actor takes the action at the peak."""

    def act(self, observations, previous=None):
        return torch.full((len(observations), 1), self.peak)


def _act_continuous(value, guidance=None, **settings):
    # floor 2 (two standard deviations) unless said: room to see where the pick goes
    settings = ActorConfig(**{"twin_margin": 0.0, "proposal_floor": 2.0, **settings})
    guidance = guidance or _Guidance()
    actor = SteeringActor(_GaussianPolicy(), guidance, value, num_envs=2, settings=settings)
    actor.begin(np.ones(2, dtype=bool))
    return actor.act(torch.zeros(2, 2), torch.zeros(2, dtype=torch.long)), actor


def test_ours_proposes_around_the_gaussian_mean_and_the_critic_picks():
    # code 0's mean is 1.0 in the dataset's units (scaled -0.5), std 0.4 there; Q peaks at 1.5
    action, actor = _act_continuous(_PeakedValue(1.5))
    offsets = proposal_offsets(16, 1, 2.0)[:, 0]
    best = 1.0 + 0.4 * offsets[(1.0 + 0.4 * offsets - 1.5).abs().argmin()]
    torch.testing.assert_close(action[:, 0], best.expand(2))
    assert actor.chosen.tolist() == [0, 0]
    # without proposals: the mean of the code whose mean Q values most (code 0's 1.0)
    action, _ = _act_continuous(_PeakedValue(1.5), proposals=0)
    torch.testing.assert_close(action[:, 0], torch.tensor([1.0, 1.0]))
    # a peak out of both codes' support (2 std above code 1's mean of 3.0 is 3.8): the
    # proposals stay within the floor, the critic takes code 1 and the highest of them
    action, actor = _act_continuous(_PeakedValue(10.0))
    assert actor.chosen.tolist() == [1, 1]
    assert 3.0 < float(action[0, 0]) <= 3.8 + 1e-5  # |z| <= 2 std of 0.4
    # the default floor, 0.5 nats: one standard deviation
    assert ActorConfig().proposal_floor == 0.5
    action, _ = _act_continuous(_PeakedValue(10.0), proposal_floor=0.5)
    assert 3.0 < float(action[0, 0]) <= 3.4 + 1e-5


def test_the_twin_band_keeps_the_gaussian_mean_where_the_critics_disagree():
    # Q peaks at 1.5; the twin critics disagree 3 per unit away from 1.0 (code 0's mean)
    action, _ = _act_continuous(_PeakedValue(1.5, disagreement=3.0), twin_margin=1.0)
    torch.testing.assert_close(action[:, 0], torch.tensor([1.0, 1.0]))
    # where they agree (0.1 per unit) the critic moves off the mean towards the peak
    action, _ = _act_continuous(_PeakedValue(1.5, disagreement=0.1), twin_margin=1.0)
    assert 1.2 < float(action[0, 0]) < 1.8


def test_the_value_stages_own_action_joins_the_proposals_onto_its_floor():
    # one candidate code (0: mean 1.0, std 0.4 in the dataset's units); Q and IQL's actor
    # both at 3.0, five standard deviations out; the proposals reach one (1.4)
    value, one_code = _PeakedValueWithActor(3.0), _Guidance(probs=(1.0, 0.0))
    assert ActorConfig().value_actor_floor == 0.0  # left out by default
    action, _ = _act_continuous(value, one_code, proposal_floor=0.5)
    assert float(action.max()) <= 1.4 + 1e-5
    # pulled in onto 2 nats: two standard deviations along its direction
    action, _ = _act_continuous(value, one_code, proposal_floor=0.5, value_actor_floor=2.0)
    torch.testing.assert_close(action[:, 0], torch.tensor([1.8, 1.8]))
    # a floor beyond it: the value stage's action itself
    action, _ = _act_continuous(value, one_code, proposal_floor=0.5, value_actor_floor=50.0)
    torch.testing.assert_close(action[:, 0], torch.tensor([3.0, 3.0]))
    # the mean only (no proposals): nothing joins
    action, _ = _act_continuous(value, one_code, proposals=0, value_actor_floor=50.0)
    torch.testing.assert_close(action[:, 0], torch.tensor([1.0, 1.0]))


def test_proposal_settings_are_checked():
    with pytest.raises(ConfigError, match=r"actor\.proposals: must be an integer"):
        load_experiment("tailgate-d2t2-steer-n", {"actor.proposals": -1})
    with pytest.raises(ConfigError, match=r"actor\.proposal_floor: must be >= 0"):
        load_experiment("tailgate-d2t2-steer-n", {"actor.proposal_floor": -0.5})
    with pytest.raises(ConfigError, match=r"actor\.value_actor_floor: must be >= 0"):
        load_experiment("tailgate-d2t2-steer-n", {"actor.value_actor_floor": -1})


@pytest.mark.slow
def test_served_histories_replay_together_as_they_would_one_at_a_time():
    """Serving replays every history of a request in one batch (issue 33): the same actions
    as replaying each alone, for histories of different lengths, through ours' proposals."""
    from d2t2.actors.histories import History
    from d2t2.bundle import load_bundle
    from d2t2.data.sources import load_trajectories
    from d2t2.pipeline import run_pipeline

    result = run_pipeline(
        "tailgate-d2t2-steer-n", {}, smoke=True, progress=False, evaluate=False, register=False
    )
    bundle = load_bundle(result.bundle_path)
    assert bundle.modules["policy"].stochastic  # the Gaussian head: proposals are picked
    store = load_trajectories(result.dataset_id)
    histories = []
    for episode, length in enumerate((1, 7, 3, 12)):
        start = int(store.episode_starts[episode])
        steps = slice(start, start + length)
        histories.append(
            History(
                store.observations[steps],
                store.actions[start : start + length - 1],
                store.rewards[start : start + length - 1],
            )
        )
    together = SteeringActor.history_actions(bundle, histories)
    alone = np.concatenate([SteeringActor.history_actions(bundle, [h]) for h in histories])
    np.testing.assert_allclose(together, alone, atol=1e-5)
