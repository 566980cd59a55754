"""One batched actor per method (paper Algorithm 2 and its baselines).

The rollout engine (:mod:`d2t2.evaluation.rollout`) drives every actor through three calls per
environment step, for all ``B`` sub-environments at once:

* :meth:`Actor.begin` ``(rows)`` - these rows start a new episode: forget their history
  (window rows are cleared to padding, KV-cache rows masked out with
  :meth:`d2t2.nn.KVCache.reset_rows`, the return-to-go is reset to the target);
* :meth:`Actor.act` ``(observations, timesteps)`` - a_t for every row (discrete: int64 (B,);
  continuous: the policy's tanh mean in [-1, 1], (B, A));
* :meth:`Actor.record` ``(actions, timesteps, rewards)`` - the action actually taken goes into
  the policy's context (the next step's ``(cond, s, a)`` history) and the rewards decrement
  DT's return-to-go.

Modes: the transformers run in one of :mod:`d2t2.evaluation.modes` (``"window"`` on a
:class:`StepHistory` shared by the guidance model and the policy, ``"cache"`` on KV caches).

The actor of a method and the token its policy receives come from the method's record
(:mod:`d2t2.methods`); the token is computed by :class:`d2t2.conditioning.Token` on the actor's
window of the last steps (``"window"``), or from g_zeta's KV cache (``"cache"``). DT's
``returns_to_go`` column holds ``target - sum of rewards so far`` (DT(m): the dataset's top
return); IQL has no transformer and acts with its actor's greedy action ``value.act(s_t)``.
Ours, ``d2t2-steer(-n)``, runs :class:`SteeringActor`: its token is a choice among g_zeta's
likely codes, made by the critic, rather than a function of the history.

Every actor keeps the last G_t it computed in :attr:`Actor.guidance` (D2T2 methods only), which
the FrozenLake plots use to show where the guidance points.
"""

from __future__ import annotations

import numpy as np
import torch

from d2t2.conditioning import Token, previous_of_last
from d2t2.config.schema import ActorConfig
from d2t2.errors import ModelError
from d2t2.evaluation.modes import EvaluationMode, resolve_mode
from d2t2.methods import Method, get_method


class StepHistory:
    """The last ``K`` steps of every row, kept as a left-padded window batch.

    Preallocated tensors ``(B, K, ...)`` under the window-batch keys of docs/INTERFACES.md
    (``observations`` raw, ``actions``, ``timesteps``, ``mask`` and the conditioning
    ``column``, raw units). :meth:`push` shifts every row left by one step and writes step t at
    position K-1; a row that :meth:`begin` cleared holds padding (zeros, ``mask`` False,
    timestep 0) until its new episode's steps push it out, exactly like
    :func:`d2t2.data.windows.gather_windows`. :meth:`window` ``(k)`` is the batch of the last
    ``k <= K`` steps, so models with different context lengths share one history.
    """

    def __init__(
        self,
        num_envs: int,
        context_length: int,
        obs_dim: int,
        discrete_actions: bool,
        action_dim: int,
        column: str | None = None,
    ) -> None:
        B, K = int(num_envs), int(context_length)
        self.context_length = K
        self.column = column
        self.columns: dict[str, torch.Tensor] = {
            "observations": torch.zeros(B, K, obs_dim),
            "actions": (
                torch.zeros(B, K, dtype=torch.int64)
                if discrete_actions
                else torch.zeros(B, K, action_dim)
            ),
            "timesteps": torch.zeros(B, K, dtype=torch.int64),
            "mask": torch.zeros(B, K, dtype=torch.bool),
        }

    def begin(self, rows: torch.Tensor) -> None:
        """Clear the rows where ``rows`` (B,) is True to padding (out of place, so it works in
        and out of inference mode)."""
        for name, x in self.columns.items():
            keep = ~rows.view(-1, *([1] * (x.dim() - 1)))
            self.columns[name] = x * keep if x.dtype != torch.bool else x & keep

    def push(self, observations: torch.Tensor, timesteps: torch.Tensor) -> None:
        """Step t of every row: shift left by one, then s_t and t at position K-1. The action
        and conditioning slots of step t stay zero until :meth:`set`."""
        for name, x in self.columns.items():
            x = torch.roll(x, -1, dims=1)
            x[:, -1] = 0
            self.columns[name] = x
        self.columns["observations"][:, -1] = observations
        self.columns["timesteps"][:, -1] = timesteps
        self.columns["mask"][:, -1] = True

    def set(self, name: str, values: torch.Tensor) -> None:
        """Step t's ``actions`` (once taken) or conditioning column (once computed; the first
        call allocates the column with the shape of ``values``)."""
        if name not in self.columns:
            B, K = self.columns["mask"].shape
            self.columns[name] = torch.zeros(B, K, *values.shape[1:], dtype=values.dtype)
        self.columns[name][:, -1] = values

    def window(self, k: int) -> dict[str, torch.Tensor]:
        """The window batch of each row's last ``k`` steps (B, k, ...)."""
        return {name: x[:, -k:] for name, x in self.columns.items()}


class Actor:
    """Base: a stateless actor (IQL). Subclasses keep per-row episode state."""

    #: The last G_t per row (B, obs_dim), raw observation space; None for non-D2T2 methods.
    guidance: torch.Tensor | None = None

    def begin(self, rows: np.ndarray) -> None:
        """``rows`` (B,) bool: these sub-environments start a new episode."""

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        """The actions taken at ``timesteps`` and the rewards they earned."""


class PreviousObservations:
    """s_{t-1} of every row for a value stage with ``previous_observation`` where no
    :class:`StepHistory` holds it (the IQL actor, cache mode): s_t itself at an episode's first
    step, as ``Trajectories.previous_observations``."""

    def __init__(self) -> None:
        self.last: torch.Tensor | None = None
        self.first: torch.Tensor | None = None

    def begin(self, rows: torch.Tensor) -> None:
        self.first = rows if self.first is None else self.first | rows

    def __call__(self, observations: torch.Tensor) -> torch.Tensor:
        """s_{t-1} of each row; remembers s_t for the next step."""
        previous = observations if self.last is None else self.last
        if self.first is not None:
            previous = torch.where(self.first[:, None], observations, previous)
        self.last, self.first = observations.clone(), None
        return previous


class IQLActor(Actor):
    """The IQL baseline: the value stage's actor network, one state at a time (no context but
    the previous observation, for a value stage that reads it)."""

    def __init__(self, value_module) -> None:
        self.value = value_module
        self.previous = PreviousObservations()

    def begin(self, rows: np.ndarray) -> None:
        self.previous.begin(torch.from_numpy(np.asarray(rows, dtype=bool)))

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        return self.value.act(observations, self.previous(observations))


class TransformerActor(Actor):
    """A DT-family policy conditioned on ``token``, stepped in ``mode`` (module docstring): on
    one :class:`StepHistory` shared with the guidance model (``"window"``) or on KV caches of
    their own (``"cache"``)."""

    def __init__(
        self,
        policy,
        token: Token,
        num_envs: int,
        *,
        rtg_target: float | None = None,
        mode: EvaluationMode = "auto",
    ) -> None:
        self.policy = policy
        self.token = token
        self.kind = token.kind
        self.guidance_model = token.guidance
        self.mode = resolve_mode(mode, policy, self.guidance_model)
        self.rtg_target = rtg_target
        self.rtg = torch.full((num_envs,), float(rtg_target or 0.0))
        self.cache = self.guidance_cache = self.history = None
        if self.mode == "cache":
            self.cache = policy.new_cache()
            self.previous = PreviousObservations()
            if self.guidance_model is not None:
                self.guidance_cache = self.guidance_model.new_cache()
        else:
            hp = policy.hparams
            self.history = StepHistory(
                num_envs,
                max(int(hp.context_length), token.context_length),
                hp.obs_dim,
                hp.discrete_actions,
                hp.action_dim,
                column=policy.column,
            )

    def begin(self, rows: np.ndarray) -> None:
        mask = torch.from_numpy(np.asarray(rows, dtype=bool))
        if self.history is not None:
            self.history.begin(mask)
        else:
            self.cache.reset_rows(mask)
            self.previous.begin(mask)
            if self.guidance_cache is not None:
                self.guidance_cache.reset_rows(mask)
        if self.rtg_target is not None:
            self.rtg[mask] = float(self.rtg_target)

    def _cached_token(self, obs: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor | None:
        """The token in cache mode: g_zeta steps its own KV cache; the other kinds read the
        current step (in a two-step window after s_{t-1}, for a critic that reads it)."""
        if self.kind in ("guidance", "latent"):
            self.guidance = self.guidance_model.observe(self.guidance_cache, obs, timesteps)
            return self.token.from_guidance(self.guidance)
        step = {
            "observations": torch.stack([self.previous(obs), obs], 1),
            "timesteps": timesteps[:, None].repeat(1, 2),
            "returns_to_go": self.rtg[:, None].repeat(1, 2),
            "mask": torch.ones(len(obs), 2, dtype=torch.bool),
        }
        return self.token(step)

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        if self.history is None:
            cond = self._cached_token(observations, timesteps)
            return self.policy.observe(self.cache, observations, timesteps, cond)
        self.history.push(observations, timesteps)
        if self.kind == "rtg":
            self.history.set("returns_to_go", self.rtg)
        if self.kind in ("guidance", "latent"):
            window = self.history.window(self.token.context_length)
            self.guidance = self.guidance_model.predict_guidance(window)
            cond = self.token.from_guidance(self.guidance)
        else:
            cond = self.token(self.history.window(self.token.context_length))
        if cond is not None:
            self.history.set(self.history.column, cond)
        return self.policy.predict_action(
            self.history.window(int(self.policy.hparams.context_length))
        )

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        if self.history is None:
            self.policy.append_action(self.cache, actions, timesteps)
        else:
            self.history.set("actions", actions)
        if self.kind == "rtg":
            # DT: the target shrinks by every reward collected (Chen et al., 2021, Algorithm 1).
            self.rtg -= torch.as_tensor(rewards, dtype=torch.float32)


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
       greedy one only): the policy proposes, the critic picks; with continuous ones, the
       policy's action;
    4. the best-scoring code (ties to the more probable one) becomes step t's token, its action
       the action. ``select="argmax"`` skips 2-3 and takes the most probable code.

    The critic overrides the policy's own pick - the most probable code and the greedy action
    under it - only when its choice's Q is higher by more than ``q_margin`` (in the return's
    units): where the critic ties actions up to its noise (deterministic FrozenLake, where every
    safe action is worth the goal while time is left), its argmax is a coin flip and the policy
    knows the way.

    ``settings`` (:class:`d2t2.config.ActorConfig`, the experiment's ``actor:`` section as the
    bundle recorded it) holds ``min_prob``, ``action_min_prob``, ``select`` and ``q_margin``.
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
        #: the chosen code's index per row at the last step (diagnostics)
        self.chosen: torch.Tensor | None = None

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
            actions = self.policy.predict_action(window)  # (M, A)
            q = self.value.q_value(states[0], actions, *states[1:]) + bonus  # (M,)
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
        q = self.value.q_values(observations, timesteps, previous)  # (M, n), one critic forward
        q[torch.arange(len(q)), greedy] += bonus
        best_q, best_a = q.masked_fill(~plausible, float("-inf")).max(-1)
        return best_a, best_q

    def record(self, actions: torch.Tensor, timesteps: torch.Tensor, rewards: np.ndarray) -> None:
        self.history.set("actions", actions)


def _module(bundle, name: str):
    module = bundle.modules.get(name)
    if module is None:
        raise ModelError(
            f"{bundle.path}: method {bundle.method!r} needs a {name!r} module, which the bundle "
            f"does not hold (it has {', '.join(sorted(bundle.modules)) or 'none'})"
        )
    return module


def bundle_method(bundle) -> Method:
    try:
        return get_method(bundle.method)
    except Exception:
        raise ModelError(
            f"{bundle.path}: unknown method {bundle.method!r} in the manifest"
        ) from None


def bundle_mode(bundle, mode: EvaluationMode = "auto") -> str | None:
    """The resolved mode ``bundle``'s actor runs in; None for IQL (no transformer)."""
    method = bundle_method(bundle)
    if method.actor != "transformer":
        resolve_mode(mode)  # still reject a bad name
        # the steering actor scores its candidates on window batches
        return "window" if method.actor == "steering" else None
    guided = method.token in ("guidance", "latent")
    return resolve_mode(
        mode, _module(bundle, "policy"), _module(bundle, "guidance") if guided else None
    )


def make_actor(
    bundle,
    num_envs: int,
    rtg_target: float | None = None,
    mode: EvaluationMode = "auto",
    settings: ActorConfig | None = None,
) -> Actor:
    """The actor of ``bundle``'s method; ``rtg_target`` is required for DT only; ``settings``
    (ours only) default to the bundle's own (:attr:`d2t2.serving.bundle.Bundle.actor`)."""
    method = bundle_method(bundle)
    for name in method.bundle_modules:
        _module(bundle, name)
    if method.actor == "iql":
        return IQLActor(bundle.modules["value"])
    if method.actor == "steering":
        m = bundle.modules
        settings = settings or bundle.actor
        return SteeringActor(
            m["policy"], m["guidance"], m["value"], num_envs, m.get("latent"), settings
        )
    if method.token == "rtg" and rtg_target is None:
        raise ValueError("a return-conditioned policy needs rtg_target")
    token = Token(method.token, bundle.modules)
    return TransformerActor(
        bundle.modules["policy"],
        token,
        num_envs,
        rtg_target=rtg_target if method.token == "rtg" else None,
        mode=mode,
    )


def obs_dim_of(bundle) -> int:
    """The flat observation size every module of the bundle was built for."""
    dims = {int(m.hparams.obs_dim) for m in bundle.modules.values()}
    if len(dims) != 1:
        raise ModelError(f"{bundle.path}: modules disagree on obs_dim ({sorted(dims)})")
    return dims.pop()


def action_spec_of(bundle) -> tuple[bool, int]:
    """(discrete, action_dim) of the module that acts (the policy, or IQL's value stage)."""
    module = bundle.modules.get("policy") or _module(bundle, "value")
    return bool(module.hparams.discrete_actions), int(module.hparams.action_dim)


__all__ = [
    "Actor",
    "IQLActor",
    "SteeringActor",
    "StepHistory",
    "TransformerActor",
    "action_spec_of",
    "bundle_method",
    "bundle_mode",
    "make_actor",
    "obs_dim_of",
]
