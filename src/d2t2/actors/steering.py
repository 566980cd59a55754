"""Ours: the steering actor of ``d2t2-steer`` / ``d2t2-steer-n`` (docs/methods.md)."""

from __future__ import annotations

import numpy as np
import torch

from d2t2.actors.base import Actor, StepHistory
from d2t2.actors.modes import EvaluationMode, resolve_mode
from d2t2.conditioning import previous_of_last
from d2t2.config.schema import ActorConfig
from d2t2.errors import ModelError
from d2t2.nn import lower_bound, spread


class SteeringActor(Actor):
    """Ours (``d2t2-steer`` / ``d2t2-steer-n``, docs/methods.md): steer by the critic.

    Every step, on one :class:`StepHistory` (window batches):

    1. g_zeta (``head="codebook"``) gives p(code | s_{t-k..t}) over the codebook of steering
       targets; the candidates are the codes with probability >= ``min_prob`` (and always the
       most probable one): targets the data pursued from such histories, nothing outside it;
    2. the policy is run once per candidate, with that code (or its VAE encoding) as step t's
       token, the earlier steps keeping the tokens actually chosen;
    3. each candidate is scored by Q(s_t, a[, t]) of the value stage - the expected return of
       the action that pursues it, never V(target), which rewards a lucky target. With discrete
       actions, a is the best-Q action among those the guided policy gives probability >=
       ``action_min_prob`` under that code (its greedy action always; 0: every action, 1: the
       greedy one only): the policy proposes, the critic picks. With continuous ones, a is
       the best-Q action among the Gaussian head's mean and ``proposals`` actions around it
       where the head's log-likelihood is at most ``proposal_floor`` below its mode's (issue
       31; with the deterministic head, the mean);
    4. the best-scoring code (ties to the more probable one) becomes step t's token, its action
       the action. ``select="argmax"`` skips 2-3 and takes the most probable code.

    Where the critic may go beyond the policy (issue 30): each Q gets a band of ``twin_margin``
    times |Q_1 - Q_2|, the disagreement of the twin critics there - an ensemble's measure of
    how little the data pins that Q down - and an action other than the guided policy's greedy
    one (continuous: its mean) under its code is taken only if its lower bound, Q less the band,
    is above the greedy action's upper bound, Q plus its band. So the critic takes an action
    the policy would not where the data shows it is better, and keeps the policy's proposal
    where it ties actions up to its noise (deterministic FrozenLake, where every safe action is
    worth the goal while time is left and its plain argmax bumped into walls). ``q_margin``
    (0 by default) adds a fixed lead, in the return's units, to the policy's own pick (the most
    probable code and the greedy action under it).

    ``settings`` (:class:`d2t2.config.ActorConfig`, the experiment's ``actor:`` section as the
    bundle recorded it) holds ``min_prob``, ``action_min_prob``, ``select``, ``q_margin``,
    ``twin_margin``, ``proposals``, ``proposal_floor`` and ``value_actor_floor``.
    """

    def __init__(
        self,
        policy,
        guidance,
        value,
        num_envs: int,
        latent=None,
        settings: ActorConfig | None = None,
    ) -> None:
        if not getattr(guidance, "codebook_head", False):
            raise ModelError("the steering actor needs a guidance stage with head='codebook'")
        self.policy, self.guidance_model, self.value = policy, guidance, value
        hp = policy.hparams
        self.discrete = bool(hp.discrete_actions)
        self.context_length = int(hp.context_length)
        self.history = StepHistory(
            num_envs,
            # >= 2: a value stage with previous_observation reads s_{t-1} from the history
            max(self.context_length, int(guidance.hparams.context_length), 2),
            hp.obs_dim,
            hp.discrete_actions,
            hp.action_dim,
            column=policy.column,
        )
        self.codes = guidance.codes()  # (C, obs_dim) raw
        # the policy's token for each code: the code itself, or its VAE encoding (eq. 7)
        self.tokens = self.codes if latent is None else latent.encode(self.codes)
        self.valid = guidance.code_valid.clone()
        settings = settings or ActorConfig()
        self.min_prob = float(settings.min_prob)
        self.action_min_prob = float(settings.action_min_prob)
        self.select = settings.select
        self.q_margin = float(settings.q_margin)
        self.twin_margin = float(settings.twin_margin)
        # the proposals' offsets from the head's mean in standard deviations: fixed, so acting
        # is deterministic (in-process, in serving, across runs) without a random state
        stochastic = not self.discrete and getattr(policy, "stochastic", False)
        self.offsets = proposal_offsets(
            int(settings.proposals) if stochastic else 0,
            int(hp.action_dim),
            float(settings.proposal_floor),
        )
        self.value_actor_floor = float(settings.value_actor_floor) if stochastic else 0.0
        #: the chosen code's index per row at the last step (diagnostics)
        self.chosen: torch.Tensor | None = None

    @classmethod
    def from_bundle(
        cls, bundle, num_envs: int, *, settings: ActorConfig | None = None, **_
    ) -> SteeringActor:
        """``settings`` default to the bundle's own (:attr:`d2t2.bundle.Bundle.actor`)."""
        m = bundle.modules
        settings = settings or bundle.actor
        return cls(m["policy"], m["guidance"], m["value"], num_envs, m.get("latent"), settings)

    @classmethod
    def mode_of(cls, bundle, mode: EvaluationMode = "auto") -> str:
        resolve_mode(mode)  # still reject a bad name
        return "window"  # the candidates are scored on window batches

    # history_actions: the base class's replay. Each step's token is the code the actor *chose*
    # at that step, which depends on the choices before it, so nothing shorter reproduces it.

    def begin(self, rows: np.ndarray) -> None:
        self.history.begin(torch.from_numpy(np.asarray(rows, dtype=bool)))

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        self.history.push(observations, timesteps)
        g = self.guidance_model
        probs = g.code_probs(self.history.window(int(g.hparams.context_length)))  # (B, C)
        best_prob = probs.argmax(-1)
        # step t's token slot exists from here on; the candidates overwrite it below
        self.history.set(self.history.column, self.tokens[best_prob])
        if self.select == "argmax":
            choice = best_prob
            action = self.policy.predict_action(self.history.window(self.context_length))
        else:
            choice, action = self._by_q(probs, best_prob, observations, timesteps)
        self.history.set(self.history.column, self.tokens[choice])
        self.chosen = choice
        self.guidance = self.codes[choice]
        return action

    def _by_q(self, probs, best_prob, observations, timesteps):
        B, C = probs.shape
        previous = previous_of_last(self.history.window(2))
        candidate = (probs >= self.min_prob) & self.valid
        candidate[torch.arange(B), best_prob] = True
        rows, codes = candidate.nonzero(as_tuple=True)  # every (row, candidate) pair
        window = {name: x[rows] for name, x in self.history.window(self.context_length).items()}
        column = window[self.history.column].clone()
        column[:, -1] = self.tokens[codes]
        window[self.history.column] = column
        states = (observations[rows], timesteps[rows], previous[rows])
        # the policy's own pick (the most probable code, its greedy action) is ahead by q_margin
        bonus = self.q_margin * (codes == best_prob[rows]).float()
        if self.discrete:
            actions, q = self._plausible_actions(window, *states, bonus)
        else:
            actions, q = self._proposed_actions(window, *states, bonus)
        # ties (several codes that make the same action) go to the more probable code
        table = torch.full((B, C), float("-inf"))
        table[rows, codes] = q + 1e-6 * probs[rows, codes]
        choice = table.argmax(-1)
        acts = torch.zeros((B, C, *actions.shape[1:]), dtype=actions.dtype)
        acts[rows, codes] = actions
        return choice, acts[torch.arange(B), choice]

    def _plausible_actions(self, window, observations, timesteps, previous, bonus):
        """Per candidate, the best-Q action among those the guided policy gives probability
        >= ``action_min_prob`` (its greedy action always, ahead by ``bonus``). Returns actions
        (M,), their scores (M,)."""
        probs = self.policy.action_probs(window)  # (M, n)
        plausible = probs >= self.action_min_prob
        greedy = probs.argmax(-1)
        plausible[torch.arange(len(probs)), greedy] = True
        # the critics' disagreement bounds each Q: another action must be better at its
        # lower bound than the policy's pick at its upper one (what the data leaves open)
        q_low, band = self._banded(self.value.critic_q_values(observations, timesteps, previous))
        q = q_low - band
        rows = torch.arange(len(q))
        q[rows, greedy] = q_low[rows, greedy] + band[rows, greedy] + bonus
        best_q, best_a = q.masked_fill(~plausible, float("-inf")).max(-1)
        return best_a, best_q

    def _proposed_actions(self, window, observations, timesteps, previous, bonus):
        """Continuous actions: per candidate, the best-Q action among the head's mean and the
        proposals (:func:`proposal_offsets`), banded as :meth:`_plausible_actions` bands the
        discrete ones (the mean in the greedy action's place, ahead by ``bonus``). One forward
        of the policy for every candidate and one of the critics for every proposal. Returns
        actions (M, A) in the dataset's units and their scores (M,)."""
        policy = self.policy
        if len(self.offsets) == 1:  # the mean only (the deterministic head, or proposals 0)
            actions = policy.predict_action(window)
            return actions, self.value.q_value(observations, actions, timesteps, previous) + bonus
        mean, std = policy.action_gaussian(window)  # (M, A) each, in [-1, 1] units
        M, P = len(mean), len(self.offsets)
        proposed = mean[:, None] + std[:, None] * self.offsets  # (M, P, A)
        if self.value_actor_floor:  # the value stage's IQL action, onto the head's floor
            theirs = policy.action_scaling.normalize(self.value.act(observations, previous))
            z = onto_floor(
                (theirs.to(mean.dtype) - mean) / std.clamp(min=1e-6), self.value_actor_floor
            )
            proposed = torch.cat([proposed, (mean + std * z)[:, None]], 1)
            P += 1
        proposed = policy.action_scaling.denormalize(proposed.clamp(-1.0, 1.0))
        every = self.value.critic_q_value(
            observations.repeat_interleave(P, 0),
            proposed.reshape(M * P, -1),
            timesteps.repeat_interleave(P, 0),
            previous.repeat_interleave(P, 0),
        )
        q_low, band = self._banded(every.reshape(len(every), M, P))
        q = q_low - band
        q[:, 0] = q_low[:, 0] + band[:, 0] + bonus  # offset 0: the head's mean
        best_q, best = q.max(-1)
        return proposed[torch.arange(M), best], best_q

    def _banded(self, every: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """From every critic's Q (critics first): the critics' estimate (two: their minimum)
        and the band, ``twin_margin`` times their spread (two: |Q_1 - Q_2|)."""
        return lower_bound(every), self.twin_margin * spread(every)

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        self.history.set("actions", actions)


def proposal_offsets(count: int, action_dim: int, floor: float) -> torch.Tensor:
    """(1 + count, action_dim) offsets in standard deviations: zero (the head's mean) first,
    then ``count`` draws of a standard normal from a fixed seed, those whose log-likelihood is
    more than ``floor`` below the mode's (|z|^2 / 2 > floor) pulled in onto the floor (so a
    wide action space gets directions, not rejections)."""
    zero = torch.zeros(1, action_dim)
    if not count:
        return zero
    z = torch.randn(count, action_dim, generator=torch.Generator().manual_seed(0))
    return torch.cat([zero, onto_floor(z, floor)])


def onto_floor(z: torch.Tensor, floor: float) -> torch.Tensor:
    """Offsets ``z`` (..., A) in standard deviations, those whose log-likelihood is more than
    ``floor`` nats below the mode's (|z|^2 / 2 > floor) pulled in along their direction onto
    the floor, radius sqrt(2 floor)."""
    radius = z.norm(dim=-1, keepdim=True)
    limit = (2.0 * floor) ** 0.5
    return torch.where(radius > limit, z * limit / radius.clamp(min=1e-12), z)


__all__ = ["SteeringActor", "onto_floor", "proposal_offsets"]
