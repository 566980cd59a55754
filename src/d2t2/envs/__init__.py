"""The project's own gymnasium environments, registered under the ``d2t2/`` namespace.

Registration only records entry-point strings: the environment modules (and matplotlib, which
Tailgate uses for rendering) are imported when an environment is first made, so ``import d2t2``
stays cheap and never imports torch.

| id | module | horizon |
|---|---|---|
| ``d2t2/StochasticFrozenLake-v0`` | :mod:`d2t2.envs.frozenlake` | 100 steps (TimeLimit) |
| ``d2t2/Tailgate-v0`` | :mod:`d2t2.envs.tailgate` | 40 steps of 0.25 s |
| ``d2t2/Gambling-v0`` | :mod:`d2t2.envs.gambling` | ``steps`` decisions (3 by default) |

Envs are made by id through :mod:`d2t2.envs.make` (which also registers gymnasium-robotics'
mazes); what d2t2 knows about each task (outcomes, reported rate, optimum, plots) is its record
in :mod:`d2t2.envs.tasks`.
"""

from __future__ import annotations

import gymnasium as gym

FROZENLAKE_ID = "d2t2/StochasticFrozenLake-v0"
TAILGATE_ID = "d2t2/Tailgate-v0"
GAMBLING_ID = "d2t2/Gambling-v0"

#: id -> (entry point, max_episode_steps)
_ENVS: dict[str, tuple[str, int | None]] = {
    FROZENLAKE_ID: ("d2t2.envs.frozenlake:StochasticFrozenLakeEnv", 100),
    TAILGATE_ID: ("d2t2.envs.tailgate:TailgateEnv", 40),
    # The gambling MDP terminates by itself after its last decision: no time limit needed.
    GAMBLING_ID: ("d2t2.envs.gambling:GamblingEnv", None),
}


def register_envs() -> None:
    """Register every d2t2 environment with gymnasium (idempotent: known ids are skipped)."""
    for env_id, (entry_point, max_steps) in _ENVS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps)


__all__ = ["FROZENLAKE_ID", "GAMBLING_ID", "TAILGATE_ID", "register_envs"]
