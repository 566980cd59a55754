"""What every actor shares: the interface the rollout engine drives, the step history the
transformers read, and the IQL baseline's actor (no transformer at all).

:class:`StepHistory` keeps the last K steps of every sub-environment as a left-padded window
batch, exactly as :func:`d2t2.data.windows.gather_windows` makes them in training.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from d2t2.actors.histories import History, history_store
from d2t2.actors.modes import EvaluationMode, resolve_mode
from d2t2.bundle import bundle_spaces
from d2t2.conditioning import previous_of_last, window_tensors
from d2t2.config.schema import ActorConfig
from d2t2.data.windows import gather_windows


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
    """Base: a stateless actor (IQL). Subclasses keep per-row episode state.

    Each subclass is built from a bundle by :meth:`from_bundle` (the one dispatch on the
    method's ``actor`` is :data:`d2t2.actors.build.ACTORS`) and answers for served histories
    by :meth:`history_actions`."""

    #: The last G_t per row (B, obs_dim), raw observation space; None for non-D2T2 methods.
    guidance: torch.Tensor | None = None

    @classmethod
    def from_bundle(
        cls,
        bundle,
        num_envs: int,
        *,
        rtg_target: float | None = None,
        mode: EvaluationMode = "auto",
        settings: ActorConfig | None = None,
    ) -> Actor:
        """The actor of ``bundle`` for ``num_envs`` rows (``rtg_target``: DT; ``settings``:
        ours; ``mode``: the transformers)."""
        raise NotImplementedError

    @classmethod
    def mode_of(cls, bundle, mode: EvaluationMode = "auto") -> str | None:
        """The mode the actor runs its transformers in; None where it has none."""
        resolve_mode(mode)  # still reject a bad name
        return None

    @classmethod
    @torch.no_grad()
    def history_actions(cls, bundle, histories: Sequence[History]) -> np.ndarray:
        """a_t of each served history: by default the actor replays them from their first
        step (deterministic: the same choices as during the episode) and answers for each
        one's last. All histories replay together, one row each, so a request of B histories
        of T steps costs T batched steps rather than B x T single ones (issue 33): rows do not
        interact, as in a vectorised evaluation. A row past its last step repeats it."""
        count = len(histories)
        lengths = np.array([h.observations.shape[0] for h in histories])
        actor = cls.from_bundle(bundle, count)
        actor.begin(np.ones(count, dtype=bool))
        answers: list[np.ndarray | None] = [None] * count
        for t in range(int(lengths.max())):
            at = np.minimum(t, lengths - 1)
            step = torch.from_numpy(at.astype(np.int64))
            observations = np.stack([h.observations[i] for h, i in zip(histories, at, strict=True)])
            action = actor.act(torch.from_numpy(observations), step)
            taken = action.clone()  # the history's own action where it has one
            rewards = np.zeros(count, dtype=np.float32)
            for row, (h, i) in enumerate(zip(histories, at, strict=True)):
                if i < h.actions.shape[0]:
                    taken[row] = torch.as_tensor(h.actions[i])
                    rewards[row] = h.rewards[i]
                elif answers[row] is None:
                    answers[row] = action[row].numpy()
            actor.record(taken, step, rewards)
        return np.stack(answers)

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

    @classmethod
    def from_bundle(cls, bundle, num_envs: int, **_) -> IQLActor:
        return cls(bundle.modules["value"])

    def act(self, observations: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        return self.value.act(observations, self.previous(observations))

    @classmethod
    @torch.no_grad()
    def history_actions(cls, bundle, histories: Sequence[History]) -> np.ndarray:
        """From each history's last two steps: s_t, and s_{t-1} for a value stage that reads
        it (s_t on an episode's first step), as in the rollouts."""
        store = history_store(histories, bundle_spaces(bundle.manifest), None)
        window = window_tensors(gather_windows(store, store.episode_ends, 2, columns=()))
        observations = window["observations"][:, -1]
        return bundle.modules["value"].act(observations, previous_of_last(window)).numpy()


__all__ = ["Actor", "IQLActor", "PreviousObservations", "StepHistory"]
