"""Stage 0: Implicit Q-Learning (Kostrikov et al., 2022) - V(s), Q(s, a) and the IQL actor.

D2T2 needs an approximately optimal V for eq. 4 (and VDT conditions on V(s_t)); IQL learns one
without querying out-of-dataset actions:

* V:     min_V  E[ L2^tau( min_i Q_target_i(s, a) - V(s) ) ]          (expectile regression)
* Q:     min_Q  E[ (r + gamma (1 - done) V(s') - Q_i(s, a))^2 ]       (i = 1 .. n_critics; twins)
* actor: max_pi E[ exp(beta (Q_target(s, a) - V(s))) log pi(a | s) ]  (advantage weights <= 100)

with ``L2^tau(u) = |tau - 1(u < 0)| u^2`` and Polyak-averaged target critics. Each loss is one
named method below, in the order CORL's ``iql.py`` applies them.

Reward scale. exp(beta A) only filters actions when the advantages are O(1): with 0/1 episode
rewards they are a few hundredths and beta = 3 gives weights ~1, i.e. behaviour cloning.
:func:`corl_reward_scale` is CORL's rule for locomotion,
``max_episode_steps / (max return - min return)`` (rewards ~1 per step); the pipeline passes it
as ``reward_scale`` unless a config sets one. Training sees ``r * reward_scale``; ``value`` and
``q_value`` divide it out, so every label stays in the dataset's reward units.

Time-aware critics (``time_aware=True``). Under a time limit H the optimal policy depends on the
time left. As Pardo et al. (2018, "Time limits in RL") argue, a value function
that is to predict returns under a time limit must see the time, and then the limit is a real
terminal: V(s, t) and Q(s, a, t) read t / H as an extra input and the TD target is not
bootstrapped past the time limit (a truncation ends the horizon). The actor stays a function of
the observation alone (the IQL baseline is the standard Markov IQL policy).

``time_relabel=True`` trains the time-aware critics at a time drawn uniformly from [0, H) for
every transition instead of the time it was observed at. In a time-homogeneous MDP (the
dynamics and rewards do not depend on t; only the horizon does) a transition observed at t is an
equally valid sample at any other time, so every (s, a) the data covers informs Q(s, a, t) at
every t; without it the late times, which few episodes reach, are extrapolated. Not for tasks
whose dynamics change with time.

Previous observation (``previous_observation=True``). Where one observation does not say how
the world moves, a Markov critic averages over what it cannot see (on Tailgate a lead that
brakes and one that accelerates can sit at the same position and speed; what that cost is in
docs/methods.md, "A critic that sees the last step"). With the flag the critics and the actor read (s_t, s_{t-1}), both normalised by the observation statistics - two
stacked frames, as DQN stacks them for the same reason - with s_{-1} = s_0 at an episode's
first step: the lead's acceleration is in the input. Every caller passes ``previous`` (the
transitions view carries ``previous_observations``; the evaluation actors keep the last
observation).

Critic ensemble (``n_critics``, 2 by default: IQL's twins). With more critics, trained alike
from their own initialisations, min_i above becomes the ensemble's lower bound mean_i - std_i
(:func:`lower_bound`, which is the minimum for two), and the critics' disagreement, 2 std_i
(|Q_1 - Q_2| for two), is estimated from n draws instead of one difference: where the data pins
Q(s, a) down they agree, where it does not they drift apart (the steering actor's band).

Bounded targets (``return_min`` / ``return_max``, reward units, off by default). Where the
task's returns have known bounds, the Q regression target r + gamma V(s') is clamped to them.
Undiscounted bootstrapping (gamma 1) towards a near-max expectile has no contraction to keep
the critics' noise from compounding (what it did without the bounds: docs/methods.md, deviation
list, and docs/results.md, the value check).

Settings from the data (:meth:`ValueStage.settings_from_data`, issue 30). A user's dataset
gets the settings FrozenLake's were chosen by, as rules on what the config and the data say,
each only where the config leaves the key out (the run's params record the outcome):
binary rewards (every reward 0 or one positive value: reaching a goal, FrozenLake and PointMaze)
take the IQL paper's AntMaze temperature, ``beta`` 10, other rewards its locomotion one, 3;
``gamma`` 1 (the task's objective is the return within its time limit, FrozenLake) makes the
critic time-aware (the optimum depends on the time left), its targets bounded by the training
episodes' lowest and highest return (which assumes the data's best episode reaches the best
return the task has, true of a goal-reaching task with 0/1 returns; not of a dense reward),
and a time-aware critic relabels time (the dynamics are taken to be time-homogeneous; set
``time_relabel: false`` where they are not). docs/methods.md lists every per-task setting
before and after.

One update, one optimiser step. The three losses read the parameters as they were before the
update (V's target critics, Q's target V(s'), the actor's advantages), and each trains its own
network, so summing them and taking one backward pass and one Adam step over the three networks
gives exactly CORL's three sequential steps (Adam is per parameter; ``grad_clip`` still clips
each network's gradient on its own): the same weights, one pass through Lightning's optimiser
machinery instead of three. ``trainer.max_steps`` therefore counts whole IQL updates, and the
``updates`` buffer (saved in checkpoints) says how many were made.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics import MeanMetric

from d2t2.nn import MLP, CriticEnsemble, lower_bound
from d2t2.stages.common import (
    ActionScaling,
    DataFacts,
    StageModule,
    check_finite,
    fused_kernel,
)

EXP_ADV_MAX = 100.0
#: IQL's actor temperature on locomotion and on its AntMaze (goal-reaching) tasks (Kostrikov et
#: al. 2022, appendix B)
BETA, GOAL_REACHING_BETA = 3.0, 10.0
#: the critics ours' steering actor reads its band from (issue 31; docs/methods.md, "A band
#: from five critics"): IQL's baseline keeps its twins
STEERING_CRITICS = 5
ACTOR_KINDS = ("gaussian", "deterministic")


def corl_reward_scale(return_spread: float, max_episode_steps: int) -> float:
    """CORL's reward normalisation for IQL (locomotion): ``max_episode_steps / (max return -
    min return)``, so that per-step rewards are O(1) whatever the task's units; 1.0 when every
    episode has the same return (nothing to scale by)."""
    if not return_spread > 1e-8 or not max_episode_steps:
        return 1.0
    return float(max_episode_steps) / float(return_spread)


def asymmetric_l2_loss(u: torch.Tensor, expectile: float) -> torch.Tensor:
    """Expectile regression loss ``mean(|tau - 1(u < 0)| u^2)`` (IQL eq. 5)."""
    return torch.mean(torch.abs(expectile - (u < 0).float()) * u**2)


class ValueStage(StageModule):
    """IQL on transition batches; provides ``value(observations)`` for the labels and the IQL
    baseline policy ``act(observations)``.

    Rewards are multiplied by ``reward_scale`` for training (module docstring); ``value`` and
    ``q_value`` undo it, so labels are in the dataset's reward units. With ``time_aware`` the
    critics also read ``timesteps`` (module docstring); ``value`` / ``q_value`` then take them
    and return 0 at or past ``horizon`` (no time left).
    """

    data_view = "transitions"
    derived_params = (
        *StageModule.derived_params,
        "action_dim",
        "discrete_actions",
        "horizon",
        "action_low",
        "action_high",
    )
    #: V(s_t), Q(s_t, a_t) and the steering targets G_t of eq. 4 relabelled with them
    produces = ("value", "q_value", "guidance_target")
    label_settings = ("steering_gamma",)  # eq. 4's relabelling, not the critic's training
    trainer_clips_gradients = False  # manual optimisation: training_step clips each network

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        discrete_actions: bool,
        gamma: float = 0.99,
        expectile: float = 0.7,
        beta: float = 3.0,
        tau: float = 0.005,
        reward_scale: float = 1.0,
        hidden_dim: int = 256,
        n_hidden: int = 2,
        n_critics: int = 2,
        actor: str = "gaussian",
        lr: float = 3e-4,
        grad_clip: float = 0.0,
        time_aware: bool = False,
        horizon: int | None = None,
        time_relabel: bool = False,
        previous_observation: bool = False,
        return_min: float | None = None,
        return_max: float | None = None,
        obs_mean: Sequence[float] | None = None,
        obs_std: Sequence[float] | None = None,
        action_low: Sequence[float] | None = None,
        action_high: Sequence[float] | None = None,
    ) -> None:
        super().__init__(obs_dim, grad_clip, obs_mean, obs_std)
        if return_min is not None and return_max is not None and return_min >= return_max:
            raise ValueError(
                f"return_min must be below return_max, got {return_min} and {return_max}"
            )
        if actor not in ACTOR_KINDS:
            raise ValueError(f"actor must be one of {ACTOR_KINDS}, got {actor!r}")
        if time_aware and not (horizon and horizon > 0):
            raise ValueError("time_aware critics need the horizon (the episodes' time limit)")
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.discrete = discrete_actions
        self.time_aware = bool(time_aware)
        self.reads_previous = bool(previous_observation)
        # continuous actions, as the critics read them and the actor predicts them: in [-1, 1]
        self.action_scaling = ActionScaling(action_dim, action_low, action_high)
        state_in = obs_dim * (2 if self.reads_previous else 1)
        critic_in = state_in + (1 if time_aware else 0)
        self.v_net = MLP(critic_in, 1, hidden_dim, n_hidden)
        self.q_net = CriticEnsemble(
            critic_in, action_dim, discrete_actions, hidden_dim, n_hidden, n_critics
        )
        self.q_target = copy.deepcopy(self.q_net).requires_grad_(False)
        # Discrete: logits. Continuous: tanh mean (+ a state-independent log-std, as CORL).
        self.actor = MLP(state_in, action_dim, hidden_dim, n_hidden)
        self.actor_log_std = (
            nn.Parameter(torch.zeros(action_dim))
            if not discrete_actions and actor == "gaussian"
            else None
        )
        self.register_buffer("updates", torch.tensor(0, dtype=torch.long))
        self.metrics = nn.ModuleDict(
            {
                f"{split}_{name}": MeanMetric()
                for split in ("train", "val")
                for name in ("v_loss", "q_loss", "actor_loss", "v_mean")
            }
        )

    # --- what the pipeline reads ----------------------------------------------------------

    @classmethod
    def params_from_data(cls, facts: DataFacts, method: Any, upstream: Mapping[str, Any]) -> dict:
        return {
            **super().params_from_data(facts, method, upstream),
            "action_dim": facts.action_dim,
            "discrete_actions": facts.discrete_actions,
            # IQL's beta assumes O(1) rewards per step: CORL's scale (a config may set its own)
            "reward_scale": corl_reward_scale(facts.return_spread, facts.horizon),
            "horizon": facts.horizon,
            **(
                {}  # discrete actions
                if facts.action_low is None
                else {"action_low": facts.action_low, "action_high": facts.action_high}
            ),
        }

    @classmethod
    def settings_from_data(
        cls, configured: Mapping[str, Any], facts: DataFacts, method: Any = None
    ) -> dict:
        """Settings from the data (module docstring): binary rewards take the IQL paper's
        goal-reaching ``beta``; an undiscounted critic (``gamma`` 1) sees the time left
        (``time_aware``), learns every transition at every time (``time_relabel``, which
        follows ``time_aware``) and bounds its targets by the training episodes' return range
        (``return_min`` / ``return_max``); the critic of ours' steering actor is an ensemble of
        :data:`STEERING_CRITICS` (``n_critics``: the actor's band is their spread); each only
        where the config does not set it."""
        rules: dict[str, Any] = {"beta": GOAL_REACHING_BETA if facts.binary_rewards else BETA}
        if method is not None and method.actor == "steering":
            rules["n_critics"] = STEERING_CRITICS
        if float(configured.get("gamma", 0.99)) == 1.0:
            rules["time_aware"] = True
            if facts.return_max > facts.return_min:
                rules.update(return_min=facts.return_min, return_max=facts.return_max)
        if configured.get("time_aware", rules.get("time_aware", False)):
            rules["time_relabel"] = True
        return {k: v for k, v in rules.items() if k not in configured}

    @torch.no_grad()
    def compute_labels(self, store) -> dict[str, np.ndarray]:
        """V(s_t) and Q(s_t, a_t) at every step and V(s_T) of every episode's final state (a
        time-aware critic reads t; s_T is at t = the episode's length, after s_{T-1})."""
        from d2t2.conditioning import in_batches as batched

        obs = torch.from_numpy(store.observations)
        previous = torch.from_numpy(store.previous_observations)
        actions = torch.from_numpy(store.actions)
        steps = torch.from_numpy(store.timesteps)
        final = torch.from_numpy(np.ascontiguousarray(store.final_observations))
        before_final = obs[store.episode_ends]
        final_steps = torch.from_numpy(store.episode_lengths.astype(np.int64))
        return {
            "value": batched(lambda r: self.value(obs[r], steps[r], previous[r]), store.num_steps),
            "q_value": batched(
                lambda r: self.q_value(obs[r], actions[r], steps[r], previous[r]),
                store.num_steps,
            ),
            "final_value": batched(
                lambda r: self.value(final[r], final_steps[r], before_final[r]),
                store.num_episodes,
            ),
        }

    def derive_labels(
        self, columns: Mapping[str, np.ndarray], store, *, steering_gamma: float
    ) -> dict[str, np.ndarray]:
        """Adds ``guidance_target`` (eq. 4 with ``steering_gamma``; recomputed every run, since
        it follows gamma rather than training). IQL never trains V on terminal states, so a
        terminated episode's final state is worth 0 there (docs/methods.md, deviation 2)."""
        from d2t2.data.relabel import guidance_targets

        terminated = store.terminations[store.episode_ends]
        final_for_relabel = np.where(terminated, 0.0, columns["final_value"])
        targets = guidance_targets(
            columns["value"],
            final_for_relabel,
            store.next_observations,
            store.episode_starts,
            steering_gamma,
        )
        return {
            "value": np.asarray(columns["value"], dtype=np.float32),
            "q_value": np.asarray(columns["q_value"], dtype=np.float32),
            "guidance_target": targets,
        }

    # --- networks ------------------------------------------------------------------------

    def _state(self, observations: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        """The actor's input (and the critics' but for t): the normalised observation, and the
        normalised previous one with ``previous_observation`` (module docstring)."""
        obs_n = self.normalize_observations(observations)
        if not self.reads_previous:
            return obs_n
        if previous is None:
            raise ValueError("this value stage reads the previous observation too: pass `previous`")
        return torch.cat([obs_n, self.normalize_observations(previous)], dim=-1)

    def _critic_input(self, obs_n: torch.Tensor, timesteps: torch.Tensor | None) -> torch.Tensor:
        """The critics' input: the state of :meth:`_state`, and t / H when time-aware."""
        if not self.time_aware:
            return obs_n
        if timesteps is None:
            raise ValueError("this value stage is time-aware: pass the timesteps")
        t = timesteps.to(obs_n.dtype).reshape(-1, 1) / float(self.hparams.horizon)
        return torch.cat([obs_n, t], dim=-1)

    def _no_time_left(self, timesteps: torch.Tensor | None) -> torch.Tensor | None:
        if not self.time_aware:
            return None
        return timesteps.reshape(-1) >= int(self.hparams.horizon)

    def _v(self, x: torch.Tensor) -> torch.Tensor:
        return self.v_net(x)[:, 0]

    def _actor_dist(self, obs_n: torch.Tensor):
        # no argument validation: a NaN must reach training_step's finiteness check, which
        # raises TrainingDivergedError before the step (and validation costs every update)
        out = self.actor(obs_n)
        if self.discrete:
            return torch.distributions.Categorical(logits=out, validate_args=False)
        mean = torch.tanh(out)
        if self.actor_log_std is None:
            return mean
        std = self.actor_log_std.clamp(-5.0, 2.0).exp()
        return torch.distributions.Normal(mean, std, validate_args=False)

    @torch.no_grad()
    def value(
        self,
        observations: torch.Tensor,
        timesteps: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """V(s[, t]) (B,) in reward units, from raw observations (B, obs_dim) (and the raw
        previous ones, read with ``previous_observation`` only)."""
        x = self._critic_input(self._state(observations, previous), timesteps)
        v = self._v(x) / self.hparams.reward_scale
        done = self._no_time_left(timesteps)
        return v if done is None else torch.where(done, torch.zeros_like(v), v)

    @torch.no_grad()
    def q_value(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The target critics' lower bound (:func:`lower_bound`; two critics: min_i
        Q_target_i(s, a[, t])) (B,) in reward units, for the actions (B[, A]) in the dataset's
        units."""
        return lower_bound(self.critic_q_value(observations, actions, timesteps, previous))

    @torch.no_grad()
    def critic_q_value(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Every target critic's Q of the given actions, (n_critics, B) in reward units (their
        :func:`lower_bound` is :meth:`q_value`, their :func:`spread` the critics'
        disagreement)."""
        x = self._critic_input(self._state(observations, previous), timesteps)
        q = self.q_target.every(x, self._critic_actions(actions)) / self.hparams.reward_scale
        done = self._no_time_left(timesteps)
        return q if done is None else q.masked_fill(done, 0.0)

    def _critic_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions as the critics and the actor read them: indices, or scaled to [-1, 1]."""
        return actions if self.discrete else self.action_scaling.normalize(actions)

    @torch.no_grad()
    def critic_q_values(
        self,
        observations: torch.Tensor,
        timesteps: torch.Tensor | None = None,
        previous: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Discrete actions: every target critic's Q for every action at once, (n_critics, B,
        n) in reward units (one forward of each critic; :meth:`q_value` is their
        :func:`lower_bound` column by column). Their :func:`spread` is the ensemble's measure
        of how little the data pins Q(s, a) (the steering actor's ``twin_margin``)."""
        if not self.discrete:
            raise ValueError(
                "critic_q_values needs discrete actions; use critic_q_value(observations, actions)"
            )
        x = self._critic_input(self._state(observations, previous), timesteps)
        q = self.q_target.every(x) / self.hparams.reward_scale
        done = self._no_time_left(timesteps)
        return q if done is None else q.masked_fill(done[None, :, None], 0.0)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """The IQL policy's greedy action: argmax of the logits, or the (tanh) mean."""
        dist = self._actor_dist(self._state(observations, previous))
        if self.discrete:
            return dist.probs.argmax(-1)
        mean = dist if isinstance(dist, torch.Tensor) else dist.mean
        return self.action_scaling.denormalize(mean)

    # --- losses (IQL) --------------------------------------------------------------------

    def _unpack(self, batch):
        """(actor input, critic input, actions, scaled rewards, next critic input, done)."""
        obs_n = self._state(batch["observations"], batch.get("previous_observations"))
        next_n = self._state(batch["next_observations"], batch["observations"])
        rewards = batch["rewards"] * self.hparams.reward_scale
        done = batch["terminals"].float()
        actions = self._critic_actions(batch["actions"])
        if not self.time_aware:
            return obs_n, obs_n, actions, rewards, next_n, done
        horizon = int(self.hparams.horizon)
        if self.hparams.time_relabel and self.training:
            # a time-homogeneous transition is a sample of the dynamics at any time: train the
            # critics at times drawn uniformly over the horizon (module docstring)
            t = torch.randint(0, horizon, batch["timesteps"].shape, device=obs_n.device)
        else:
            t = batch["timesteps"]
            # the data's time-limit truncations end the horizon as well
            done = torch.maximum(done, batch["truncations"].float())
        # the time limit ends the horizon: no bootstrap past it (Pardo et al., 2018)
        done = torch.maximum(done, (t + 1 >= horizon).float())
        x = self._critic_input(obs_n, t)
        next_x = self._critic_input(next_n, t + 1)
        return obs_n, x, actions, rewards, next_x, done

    def _v_loss(self, x, actions, v) -> tuple[torch.Tensor, torch.Tensor]:
        """Expectile regression of V (``v`` = V(x)) towards the target critics; returns (loss,
        advantage)."""
        with torch.no_grad():
            target_q = self.q_target(x, actions)
        adv = target_q - v
        return asymmetric_l2_loss(adv, self.hparams.expectile), adv

    def _q_targets(self, next_v, rewards, terminals) -> torch.Tensor:
        """r + gamma (1 - done) V(s'), within the return bounds when they are set (module
        docstring); scaled units."""
        targets = rewards + (1.0 - terminals) * self.hparams.gamma * next_v
        low, high = self.hparams.get("return_min"), self.hparams.get("return_max")
        if low is None and high is None:
            return targets
        scale = self.hparams.reward_scale
        return targets.clamp(
            min=None if low is None else low * scale, max=None if high is None else high * scale
        )

    def _q_loss(self, next_v, x, actions, rewards, terminals) -> torch.Tensor:
        """TD regression of every critic to :meth:`_q_targets`."""
        targets = self._q_targets(next_v, rewards, terminals)
        q = self.q_net.every(x, actions)
        return sum(F.mse_loss(q_i, targets) for q_i in q) / len(q)

    def _actor_loss(self, adv, obs_n, actions) -> torch.Tensor:
        """Advantage-weighted regression: weights exp(beta * A), clamped at 100."""
        weights = torch.exp(self.hparams.beta * adv.detach()).clamp(max=EXP_ADV_MAX)
        dist = self._actor_dist(obs_n)
        if isinstance(dist, torch.Tensor):  # deterministic actor: weighted squared error
            bc = ((dist - actions.reshape(dist.shape)) ** 2).sum(-1)
        elif self.discrete:
            bc = -dist.log_prob(actions.long())
        else:
            bc = -dist.log_prob(actions.reshape(dist.mean.shape)).sum(-1)
        return torch.mean(weights * bc)

    def _losses(self, batch) -> dict[str, torch.Tensor]:
        """The three IQL losses of one batch, all from the parameters before the update (module
        docstring), and V's mean for the logs."""
        obs_n, x, actions, rewards, next_x, terminals = self._unpack(batch)
        with torch.no_grad():
            next_v = self._v(next_x)
        v = self._v(x)
        v_loss, adv = self._v_loss(x, actions, v)
        return {
            "v_loss": v_loss,
            "q_loss": self._q_loss(next_v, x, actions, rewards, terminals),
            "actor_loss": self._actor_loss(adv, obs_n, actions),
            "v_mean": v.detach().mean() / self.hparams.reward_scale,
        }

    def _networks(self) -> dict[str, list[nn.Parameter]]:
        actor = list(self.actor.parameters())
        if self.actor_log_std is not None:
            actor.append(self.actor_log_std)
        return {
            "v": list(self.v_net.parameters()),
            "q": list(self.q_net.parameters()),
            "actor": actor,
        }

    # --- Lightning hooks -----------------------------------------------------------------

    def training_step(self, batch, batch_idx):
        optimizer = self.optimizers()
        losses = self._losses(batch)
        trained = [losses["v_loss"], losses["q_loss"], losses["actor_loss"]]
        # Before the step, one check for the three: a NaN never reaches the weights.
        if not bool(torch.isfinite(torch.stack(trained)).all()):
            for name in ("v_loss", "q_loss", "actor_loss"):
                check_finite(losses[name], f"ValueStage {name}", int(self.updates))
        optimizer.zero_grad(set_to_none=True)
        self.manual_backward(trained[0] + trained[1] + trained[2])
        if self.grad_clip > 0:
            for params in self._networks().values():
                torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        optimizer.step()
        # Polyak averaging of the target critics: theta' <- (1 - tau) theta' + tau theta.
        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.q_target.parameters()), list(self.q_net.parameters()), self.hparams.tau
            )
        self.updates += 1
        for name, value in losses.items():
            self.log_metric("train", name, value, prog_bar=name == "v_loss")

    def on_train_epoch_end(self) -> None:
        self.log("train/updates", self.updates.float())

    def validation_step(self, batch, batch_idx):
        for name, value in self._losses(batch).items():
            self.log_metric("val", name, value, prog_bar=name == "v_loss")

    def predict_step(self, batch, batch_idx):
        """V(s_t) of a transition batch: the ``value`` label column."""
        return self.value(
            batch["observations"], batch.get("timesteps"), batch.get("previous_observations")
        )

    def configure_optimizers(self):
        # one Adam over the three networks: per-parameter, so the same steps as three (module
        # docstring)
        return torch.optim.Adam(
            [p for params in self._networks().values() for p in params],
            lr=self.hparams.lr,
            **fused_kernel(self),
        )
