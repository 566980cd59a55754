"""Stage contracts (every stage, every conditioning) and small behavioural checks."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from safetensors.torch import load_file, save_file

from d2t2.errors import D2T2Error
from d2t2.stages import GuidanceStage, LatentStage, PolicyStage, TrainingDivergedError, ValueStage
from tests.batches import (
    datamodule,
    make_trajectories,
    random_trajectories,
    transition_batch,
    window_batch,
)

pytestmark = [
    pytest.mark.filterwarnings("ignore:.*does not have many workers"),
    pytest.mark.filterwarnings("ignore:.*LeafSpec"),  # Lightning 2.6 on torch 2.13
    pytest.mark.filterwarnings("ignore:.*no pre-optimization state was saved"),  # manual optim
]

OBS, ACT, K, LATENT = 3, 2, 3, 2
TINY_TF = dict(
    context_length=K,
    n_embd=16,
    n_layer=2,
    n_head=2,
    dropout=0.0,
    max_timestep=10,
    warmup_steps=1,
    lr=1e-3,
)


def _policy(conditioning, discrete=True, **kw):
    cond_dim = LATENT if conditioning == "latent" else None
    return PolicyStage(
        OBS, ACT, discrete, conditioning=conditioning, cond_dim=cond_dim, **TINY_TF, **kw
    )


# name -> (stage factory, discrete actions, label columns {name: width, 0 = scalar})
CASES = {
    "value-discrete": (lambda: ValueStage(OBS, ACT, True, hidden_dim=16), True, {}),
    "value-gaussian": (lambda: ValueStage(OBS, ACT, False, hidden_dim=16), False, {}),
    "value-deterministic": (
        lambda: ValueStage(OBS, ACT, False, hidden_dim=16, actor="deterministic"),
        False,
        {},
    ),
    "value-time-aware": (
        lambda: ValueStage(OBS, ACT, True, hidden_dim=16, time_aware=True, horizon=6),
        True,
        {},
    ),
    "value-previous-observation": (
        lambda: ValueStage(OBS, ACT, False, hidden_dim=16, previous_observation=True),
        False,
        {},
    ),
    "guidance": (lambda: GuidanceStage(OBS, **TINY_TF), True, {"guidance_target": OBS}),
    "guidance-codebook": (
        lambda: GuidanceStage(OBS, head="codebook", n_codes=4, weighting="advantage", **TINY_TF),
        True,
        {"guidance_target": OBS, "q_value": 0, "value": 0},
    ),
    "latent": (lambda: LatentStage(OBS, latent_dim=LATENT, hidden_dim=16), True, {"guidance": OBS}),
    "policy-rtg": (lambda: _policy("rtg"), True, {}),
    "policy-value": (lambda: _policy("value"), True, {"value": 0}),
    "policy-guidance": (lambda: _policy("guidance"), True, {"guidance": OBS}),
    "policy-latent": (lambda: _policy("latent"), True, {"latent": LATENT}),
    "policy-none": (lambda: _policy("none"), True, {}),
    "policy-guidance-mse": (lambda: _policy("guidance", discrete=False), False, {"guidance": OBS}),
    "policy-guidance-advantage": (
        lambda: _policy("guidance", discrete=False, weighting="advantage"),
        False,
        {"guidance": OBS, "q_value": 0, "value": 0},
    ),
    "policy-rtg-gaussian": (
        lambda: _policy("rtg", discrete=False, action_loss="gaussian"),
        False,
        {},
    ),
}


def _trainer(tmp_path=None, **kw) -> L.Trainer:
    defaults = dict(
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        devices=1,
    )
    if tmp_path is not None:
        defaults["default_root_dir"] = str(tmp_path)
    return L.Trainer(**{**defaults, **kw})


def _case(name):
    factory, discrete, labels = CASES[name]
    torch.manual_seed(0)
    store = random_trajectories(discrete, OBS, ACT, label_dims=labels)
    return factory(), store


def _outputs(stage, store) -> list[torch.Tensor]:
    """Everything deployment reads from a stage, on fixed inputs."""
    stage.eval()
    if isinstance(stage, ValueStage):
        b = transition_batch(store)
        previous = b["previous_observations"]
        return [
            stage.value(b["observations"], b["timesteps"], previous),
            stage.q_value(b["observations"], b["actions"], b["timesteps"], previous),
            stage.act(b["observations"], previous),
        ]
    if isinstance(stage, LatentStage):
        return [stage.encode(transition_batch(store)["guidance"])]
    batch = window_batch(store, K)
    if isinstance(stage, GuidanceStage):
        if stage.codebook_head:
            return [stage.predict_guidance(batch), stage.code_probs(batch), stage.codes()]
        return [stage.predict_guidance(batch)]
    return [stage(batch)[0], stage.predict_action(batch)]


@pytest.mark.parametrize("name", CASES)
def test_one_step_updates_every_parameter(name):
    stage, store = _case(name)
    before = {n: p.detach().clone() for n, p in stage.named_parameters()}
    _trainer(max_epochs=1, limit_val_batches=0).fit(stage, datamodule=datamodule(store))
    frozen = {n for n, p in stage.named_parameters() if not p.requires_grad}
    unchanged = [
        n for n, p in stage.named_parameters() if n not in frozen and torch.equal(p, before[n])
    ]
    assert not unchanged, f"{name}: not updated by a training step: {unchanged}"
    if isinstance(stage, ValueStage):
        assert frozen and all(n.startswith("q_target") for n in frozen)
        assert int(stage.updates) == 1


@pytest.mark.parametrize("name", CASES)
def test_checkpoint_round_trip_gives_identical_outputs(name, tmp_path):
    stage, store = _case(name)
    trainer, dm = _trainer(max_epochs=1, limit_val_batches=0), datamodule(store)
    trainer.fit(stage, datamodule=dm)
    assert bool(stage.stats_ready)  # filled from the data module's training episodes
    torch.testing.assert_close(stage.obs_mean, torch.as_tensor(dm.observation_stats()[0]))
    expected = _outputs(stage, store)
    # state_dict through weights-only torch.load, and through safetensors (the bundle format)
    torch.save(stage.state_dict(), tmp_path / "weights.pt")
    save_file(stage.state_dict(), tmp_path / "weights.safetensors")
    for state in (
        torch.load(tmp_path / "weights.pt", weights_only=True),
        load_file(tmp_path / "weights.safetensors"),
    ):
        fresh = type(stage)(**stage.hparams)
        fresh.load_state_dict(state)
        for a, b in zip(expected, _outputs(fresh, store), strict=True):
            torch.testing.assert_close(a, b, atol=0, rtol=0)
    # Lightning checkpoint (hyperparameters + buffers), loaded weights-only
    trainer.save_checkpoint(tmp_path / "stage.ckpt")
    loaded = type(stage).load_from_checkpoint(tmp_path / "stage.ckpt", weights_only=True)
    for a, b in zip(expected, _outputs(loaded, store), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


LOGGED = {  # per-epoch torchmetrics values every stage reports, train and val
    ValueStage: ("v_loss", "q_loss", "actor_loss", "v_mean"),
    GuidanceStage: ("loss",),
    LatentStage: ("loss", "recon", "kl"),
    PolicyStage: ("loss",),
}


@pytest.mark.parametrize("name", CASES)
def test_fast_dev_run_fit_logs_metrics(name, tmp_path):
    stage, store = _case(name)
    trainer = _trainer(tmp_path, fast_dev_run=True)
    trainer.fit(stage, datamodule=datamodule(store))
    names = list(LOGGED[type(stage)])
    if isinstance(stage, PolicyStage):
        names.append("action_accuracy" if stage.discrete else "action_mse")
    for split in ("train", "val"):
        for metric in names:
            value = trainer.callback_metrics[f"{split}/{metric}"]
            assert torch.isfinite(value), (split, metric)


# --- divergence ---------------------------------------------------------------------------


class _PoisonBatch(Callback):
    """At batch ``at``: remember the checkpoint files, then make the batch NaN."""

    def __init__(self, at: int, ckpt_dir: Path):
        self.at, self.ckpt_dir, self.files = at, ckpt_dir, None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if batch_idx == self.at:
            self.files = _digests(self.ckpt_dir)
            batch["observations"][:] = float("nan")


def _digests(directory: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.glob("*.ckpt"))
    }


@pytest.mark.parametrize("name", ["policy-rtg", "value-discrete"])
def test_non_finite_loss_raises_and_keeps_last_checkpoint(name, tmp_path):
    stage, store = _case(name)
    ckpt_dir = tmp_path / "ckpt"
    poison = _PoisonBatch(at=2, ckpt_dir=ckpt_dir)
    checkpoint = ModelCheckpoint(dirpath=ckpt_dir, every_n_train_steps=1, save_top_k=-1)
    trainer = _trainer(
        max_epochs=1, limit_val_batches=0, enable_checkpointing=True, callbacks=[checkpoint, poison]
    )
    with pytest.raises(TrainingDivergedError, match="diverged") as err:
        trainer.fit(stage, datamodule=datamodule(store, batches=4))
    assert isinstance(err.value, D2T2Error)
    assert poison.files, "checkpoints of the good steps were written"
    assert _digests(ckpt_dir) == poison.files  # nothing saved over them
    last = torch.load(ckpt_dir / sorted(poison.files)[-1], weights_only=True)
    assert all(
        torch.isfinite(v).all() for v in last["state_dict"].values() if v.is_floating_point()
    )


# --- value stage --------------------------------------------------------------------------


def test_value_stage_makes_one_optimizer_step_per_iql_update():
    stage, store = _case("value-discrete")
    trainer = _trainer(max_steps=5, max_epochs=10, limit_val_batches=0)
    trainer.fit(stage, datamodule=datamodule(store, batches=4))
    assert int(stage.updates) == 5
    assert trainer.global_step == 5  # one Adam step over V, the twin Q and the actor


def test_one_backward_over_the_three_losses_gives_the_sequential_iql_steps():
    """V, Q and the actor each read only the parameters before the update and train their own
    network, so one Adam over their summed losses makes CORL's three sequential steps (one Adam
    per network), to the bit (the value stage's docstring)."""
    torch.manual_seed(0)
    stage = ValueStage(OBS, ACT, False, hidden_dim=16, tau=0.1)
    reference = copy.deepcopy(stage)
    batch = transition_batch(_case("value-gaussian")[1])
    for module in (stage, reference):
        module.train()
        module.set_normalization([0.0] * OBS, [1.0] * OBS)
    # the stage's own update (one optimiser, one backward), outside a Trainer
    optimizer = stage.configure_optimizers()
    losses = stage._losses(batch)
    optimizer.zero_grad()
    (losses["v_loss"] + losses["q_loss"] + losses["actor_loss"]).backward()
    optimizer.step()
    with torch.no_grad():
        for target, online in zip(
            stage.q_target.parameters(), stage.q_net.parameters(), strict=True
        ):
            target.lerp_(online, 0.1)
    # CORL's order: V, then Q (with V(s') from before V moved) and the targets, then the actor
    nets = reference._networks()
    opts = {n: torch.optim.Adam(p, lr=reference.hparams.lr, fused=True) for n, p in nets.items()}
    obs_n, x, actions, rewards, next_x, terminals = reference._unpack(batch)
    with torch.no_grad():
        next_v = reference._v(next_x)
    v_loss, adv = reference._v_loss(x, actions, reference._v(x))
    for name, loss in (
        ("v", lambda: v_loss),
        ("q", lambda: reference._q_loss(next_v, x, actions, rewards, terminals)),
        ("actor", lambda: reference._actor_loss(adv, obs_n, actions)),
    ):
        opts[name].zero_grad()
        loss().backward()
        opts[name].step()
        if name == "q":
            with torch.no_grad():
                for target, online in zip(
                    reference.q_target.parameters(), reference.q_net.parameters(), strict=True
                ):
                    target.lerp_(online, 0.1)
    for (name, a), b in zip(
        stage.state_dict().items(), reference.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name


def _chain(n: int):
    """Deterministic chain s_0 .. s_{n-1} (one-hot, plus an absorbing 'dead' state n).
    Action 1: reward 1, move on (terminates after s_{n-1}); action 0: reward 0, terminate.
    Each state holds both actions equally often."""
    eye = np.eye(n + 1)
    obs, nxt, act, rew, starts = [], [], [], [], [0]
    for i in range(n):  # one 'good' episode s_0 -> ... -> end
        obs.append(eye[i]), nxt.append(eye[i + 1] if i + 1 < n else eye[n]), act.append(1)
        rew.append(1.0)
    starts.append(n)
    for i in range(n):  # one 'bad' one-step episode per state
        obs.append(eye[i]), nxt.append(eye[n]), act.append(0), rew.append(0.0)
        starts.append(starts[-1] + 1)
    return make_trajectories(
        observations=np.array(obs),
        next_observations=np.array(nxt),
        actions=np.array(act),
        rewards=np.array(rew),
        episode_starts=np.array(starts),
        n_actions=2,
    )


class _AverageValue(Callback):
    """Mean of V(s_0..s_{n-1}) over the last ``last`` updates: constant-lr Adam jitters
    around the fixed point, the average is where it settles."""

    def __init__(self, states: torch.Tensor, last: int):
        self.states, self.last, self.values = states, last, []

    def on_train_batch_end(self, trainer, stage, *args):
        if int(stage.updates) > trainer.max_steps - self.last:
            self.values.append(stage.value(self.states).numpy())


def test_iql_value_reaches_expectile_fixed_point():
    """With Q(s_i, 0) = 0 and Q(s_i, 1) = 1 + gamma V(s_{i+1}) equally likely, the tau-expectile
    of the two-point distribution gives V_i = tau (1 + gamma V_{i+1}), V_{n-1} = tau. (A mean,
    tau = 0.5, would give 0.5 at the end; the max, tau -> 1, would give 1.)"""
    n, gamma, tau = 3, 0.9, 0.7
    expected = np.zeros(n)
    for i in reversed(range(n)):
        expected[i] = tau * (1.0 + (gamma * expected[i + 1] if i + 1 < n else 0.0))
    torch.manual_seed(0)
    stage = ValueStage(n + 1, 2, True, gamma=gamma, expectile=tau, tau=0.1, hidden_dim=32, lr=3e-3)
    average = _AverageValue(torch.eye(n + 1)[:n], last=150)
    _trainer(max_steps=400, max_epochs=100, limit_val_batches=0, callbacks=[average]).fit(
        stage, datamodule=datamodule(_chain(n), batch_size=512, batches=100, val_fraction=0.0)
    )
    np.testing.assert_allclose(np.mean(average.values, axis=0), expected, atol=0.03)
    assert (stage.act(torch.eye(n + 1)[:n]) == 1).all()  # the greedy IQL action is 'good'


def test_value_stage_bounds_its_q_targets_by_the_return_bounds():
    """return_min / return_max (reward units) clamp r + gamma V(s') in the scaled units the
    critics train in; unset, the target is left alone."""
    next_v = torch.tensor([10.0, -10.0, 0.5, 1.5])  # scaled units, as the stage computes it
    rewards, terminals = torch.zeros(4), torch.tensor([0.0, 0.0, 0.0, 1.0])
    bounded = ValueStage(4, 2, True, gamma=1.0, reward_scale=2.0, return_min=0.0, return_max=1.0)
    torch.testing.assert_close(
        bounded._q_targets(next_v, rewards, terminals), torch.tensor([2.0, 0.0, 0.5, 0.0])
    )
    free = ValueStage(4, 2, True, gamma=1.0, reward_scale=2.0)
    torch.testing.assert_close(
        free._q_targets(next_v, rewards, terminals), torch.tensor([10.0, -10.0, 0.5, 0.0])
    )
    with pytest.raises(ValueError, match="return_min must be below return_max"):
        ValueStage(4, 2, True, return_min=1.0, return_max=1.0)


def _two_pasts():
    """Two kinds of two-step episodes that meet in the same state: from s = 0 or s = 1 to
    s = 0.5, where the step pays 1 after 0 and nothing after 1. Only the previous observation
    tells the two apart at 0.5."""
    obs, nxt, rew, starts = [], [], [], [0]
    for first in [0.0, 1.0] * 32:
        obs += [[first], [0.5]]
        nxt += [[0.5], [2.0]]
        rew += [0.0, 1.0 if first == 0.0 else 0.0]
        starts.append(starts[-1] + 2)
    return make_trajectories(
        observations=np.array(obs),
        next_observations=np.array(nxt),
        actions=np.zeros(len(obs), dtype=np.int64),
        rewards=np.array(rew),
        episode_starts=np.array(starts),
        n_actions=1,
    )


def test_previous_observations_restart_at_each_episode():
    store = _two_pasts()
    previous = store.previous_observations
    np.testing.assert_array_equal(previous[0::2], store.observations[0::2])  # first steps
    np.testing.assert_array_equal(previous[1::2], store.observations[0::2])  # s_{t-1}


@pytest.mark.parametrize("reads_previous", [False, True])
def test_value_stage_reading_the_previous_observation_tells_pasts_apart(reads_previous):
    """At s = 0.5, V is 1 after s = 0 and 0 after s = 1: a Markov critic can only learn their
    average, 0.5; one that reads s_{t-1} learns both (the Tailgate case, docs/methods.md)."""
    store = _two_pasts()
    torch.manual_seed(0)
    stage = ValueStage(
        1,
        1,
        True,
        gamma=0.9,
        expectile=0.5,
        tau=0.1,
        hidden_dim=32,
        lr=3e-3,
        previous_observation=reads_previous,
    )
    _trainer(max_steps=400, max_epochs=100, limit_val_batches=0).fit(
        stage, datamodule=datamodule(store, batch_size=128, batches=100, val_fraction=0.0)
    )
    labels = stage.compute_labels(store)["value"]
    after_zero, after_one = labels[1::2][0::2], labels[1::2][1::2]
    if reads_previous:
        np.testing.assert_allclose(after_zero, 1.0, atol=0.1)
        np.testing.assert_allclose(after_one, 0.0, atol=0.1)
    else:
        np.testing.assert_allclose(after_zero, after_one, atol=1e-5)
        np.testing.assert_allclose(after_zero, 0.5, atol=0.1)


def test_value_stage_that_reads_the_previous_observation_asks_for_it():
    stage = ValueStage(OBS, ACT, False, hidden_dim=16, previous_observation=True)
    with pytest.raises(ValueError, match="pass `previous`"):
        stage.value(torch.zeros(2, OBS))


# --- policy stage -------------------------------------------------------------------------


def _bandit_chain(n: int):
    """n steps, position one-hot; both actions move on, action 1 pays 1: every one of the 2^n
    action sequences once, so the return-to-go is what tells the actions apart."""
    eye = np.eye(n + 1)
    seqs = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T  # (2^n, n)
    obs = np.concatenate([eye[:n]] * len(seqs))
    nxt = np.concatenate([eye[1 : n + 1]] * len(seqs))
    act = seqs.reshape(-1)
    return make_trajectories(
        observations=obs,
        next_observations=nxt,
        actions=act,
        rewards=act.astype(float),
        episode_starts=np.arange(len(seqs) + 1) * n,
        n_actions=2,
    )


def test_dt_conditioned_on_top_return_acts_optimally():
    n = 4
    torch.manual_seed(0)
    store = _bandit_chain(n)
    stage = PolicyStage(
        n + 1,
        2,
        True,
        conditioning="rtg",
        context_length=n,
        n_embd=32,
        n_layer=1,
        n_head=1,
        dropout=0.0,
        max_timestep=n,
        lr=3e-3,
        warmup_steps=10,
    )
    _trainer(max_epochs=1, limit_val_batches=0).fit(
        stage,
        datamodule=datamodule(
            store, context_length=n, batch_size=64, batches=250, val_fraction=0.0
        ),
    )
    stage.eval()
    obs = torch.eye(n + 1)[:n]
    for target in (n, 0):  # top return -> always 1; zero return -> always 0
        cache, rtg, taken = stage.new_cache(), float(target), []
        for t in range(n):
            a = stage.observe(cache, obs[t][None], torch.tensor([t]), torch.tensor([rtg]))
            stage.append_action(cache, a, torch.tensor([t]))
            taken.append(int(a))
            rtg -= float(a)  # deterministic reward = action
        assert taken == [int(target == n)] * n, (target, taken)


def test_incremental_policy_steps_match_predict_action():
    """observe/append_action (KV cache) gives the same actions as recomputing windows, while
    the episode fits in the context."""
    stage, store = _case("policy-guidance-mse")
    stage.eval()
    batch = window_batch(store, K, steps=np.arange(K))  # first episode, steps 0..K-1
    expected = stage.predict_action(batch)
    cache = stage.new_cache()
    for t in range(K):
        row = t  # window ending at step t; its last position is step t
        a = stage.observe(
            cache,
            batch["observations"][row, -1][None],
            torch.tensor([t]),
            batch["guidance"][row, -1][None],
        )
        torch.testing.assert_close(a[0], expected[t], atol=1e-5, rtol=0)
        stage.append_action(cache, batch["actions"][row, -1][None], torch.tensor([t]))


def test_guidance_observe_matches_predict_guidance():
    stage, store = _case("guidance")
    stage.eval()
    batch = window_batch(store, K, steps=np.arange(K))
    expected = stage.predict_guidance(batch)
    cache = stage.new_cache()
    for t in range(K):
        g = stage.observe(cache, batch["observations"][t, -1][None], torch.tensor([t]))
        torch.testing.assert_close(g[0], expected[t], atol=1e-5, rtol=0)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="conditioning"):
        PolicyStage(OBS, ACT, True, conditioning="goal")
    with pytest.raises(ValueError, match="cond_dim"):
        PolicyStage(OBS, ACT, True, conditioning="latent")
    with pytest.raises(ValueError, match="actor"):
        ValueStage(OBS, ACT, False, actor="beta")
