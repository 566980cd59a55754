"""Recipe ``tailgate``: IDM drivers with a random headway per episode (SPLT's recipe).

Each episode draws a driver: the Intelligent Driver Model (v0 = 10 m/s, a = b = 1, delta = 4,
s0 = 2 m, gap measured beyond the 5 m crash distance) with time headway ``T = 1.5 * z``,
``z ~ U(z_min, z_max)``, plus N(0, noise^2) action noise (SPLT: z ~ U(0, 7), noise 0.01).
Short headways tailgate: fast when the lead goes on, a crash when it stops hard. The defaults
(z ~ U(0, 2), i.e. headways of 0 to 3 s) were chosen so that the crash rates of the datasets
are of the order of the paper's Table 4 (22.69% / 17.65% / 10.47% at d_mark 30 / 40 / 50 m);
SPLT's U(0, 7) is too cautious for that on this task (see docs/datasets.md for measurements).

References (Monte Carlo, ``ref_episodes`` episodes each, seeded): ``ref_min_score`` = uniform
random accelerations; ``ref_max_score`` = the best noiseless IDM driver with one fixed headway,
chosen from z in {0, 0.25, ..., 3} (SPLT's "best IDM controller").
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from d2t2.collect.common import (
    Collected,
    Recipe,
    default_dataset_id,
    describe_stats,
    episode_stats,
    id_part,
    mean_return,
    rollout,
)
from d2t2.envs import TAILGATE_ID
from d2t2.envs.tailgate import CRASH_GAP, V_MAX

IDM = {"v0": V_MAX, "a": 1.0, "b": 1.0, "delta": 4.0, "s0": 2.0}
REFERENCE_Z = tuple(np.round(np.arange(0.0, 3.01, 0.25), 2))


@dataclass(frozen=True)
class TailgateParams:
    d_mark: float = 50.0
    """stop-mark distance (m): the lead sees the mark this far ahead and stops just before it"""
    z_min: float = 0.0
    z_max: float = 2.0
    """per-episode headway T = 1.5 * z with z ~ U(z_min, z_max)"""
    noise: float = 0.01
    """standard deviation of the Gaussian action noise"""
    ref_episodes: int = 300
    """episodes per Monte Carlo reference estimate"""

    def problems(self) -> dict[str, str]:
        out = {}
        if not 1.0 < self.d_mark <= 100.0:
            out["d_mark"] = "must lie in (1, 100] m"
        if self.z_min < 0:
            out["z_min"] = "must be >= 0"
        if self.z_max < self.z_min:
            out["z_max"] = "must be >= z_min"
        if self.noise < 0:
            out["noise"] = "must be >= 0"
        if self.ref_episodes < 1:
            out["ref_episodes"] = "must be >= 1"
        return out


def idm_acceleration(obs: np.ndarray, headway: float) -> float:
    """IDM acceleration of the ego for state ``[ego_x, ego_v, lead_x, lead_v]``, clipped to
    +-0.99 as in SPLT."""
    ego_x, ego_v, lead_x, lead_v = (float(v) for v in obs)
    gap = max(lead_x - ego_x - CRASH_GAP, 1e-3)
    s_star = (
        IDM["s0"] + ego_v * headway + ego_v * (ego_v - lead_v) / (2 * np.sqrt(IDM["a"] * IDM["b"]))
    )
    accel = IDM["a"] * (1 - (ego_v / IDM["v0"]) ** IDM["delta"] - (s_star / gap) ** 2)
    return float(np.clip(accel, -0.99, 0.99))


def idm_driver(z: float, noise: float, rng: np.random.Generator):
    """A policy ``(obs, t) -> action`` for headway ``1.5 * z`` with N(0, noise^2) noise."""
    headway = 1.5 * z

    def act(obs, _t):
        accel = idm_acceleration(obs, headway)
        if noise > 0:
            accel += noise * rng.standard_normal()
        return np.array([np.clip(accel, -1.0, 1.0)], dtype=np.float32)

    return act


def _references(d_mark: float, seed: int, episodes: int) -> tuple[float, float, float]:
    """(random-policy mean return, best fixed-headway IDM mean return, its z)."""
    env = gym.make(TAILGATE_ID, d_mark=d_mark)
    rng = np.random.default_rng(seed)

    def random_policy(_obs, _t):
        return rng.uniform(-1.0, 1.0, size=1).astype(np.float32)

    ref_min = mean_return(env, lambda e: random_policy, episodes, seed)
    best, best_z = -np.inf, 0.0
    for z in REFERENCE_Z:
        driver = idm_driver(float(z), 0.0, rng)
        score = mean_return(env, lambda e, driver=driver: driver, episodes, seed)
        if score > best:
            best, best_z = score, float(z)
    return ref_min, best, best_z


def _collect(params: TailgateParams, seed: int, episodes: int, advance) -> Collected:
    env = gym.make(TAILGATE_ID, d_mark=params.d_mark)
    rng = np.random.default_rng(seed)
    buffers, headways = [], []
    for e in range(episodes):
        z = float(rng.uniform(params.z_min, params.z_max))
        headways.append(1.5 * z)
        buffer, _ = rollout(env, idm_driver(z, params.noise, rng), seed=seed if e == 0 else None)
        buffers.append(buffer)
        advance()
    # References use their own seed stream, so changing their size never changes the data.
    ref_min, ref_max, best_z = _references(params.d_mark, seed + 1, params.ref_episodes)
    stats = episode_stats(TAILGATE_ID, buffers)
    description = (
        f"Tailgate driving ({TAILGATE_ID}), stop mark distance d_mark = {params.d_mark:g} m. "
        f"Behaviour: IDM drivers (v0 10 m/s, a = b = 1, delta 4, s0 2 m) with headway "
        f"T = 1.5 z, z ~ U({params.z_min:g}, {params.z_max:g}) drawn per episode, plus "
        f"N(0, {params.noise:g}^2) action noise; seed {seed}. Reward: distance driven / 100 m "
        f"per step, -1 on a crash. References over {params.ref_episodes} episodes: uniform random "
        f"accelerations {ref_min:.4f} (ref_min_score), best noiseless IDM (z = {best_z:g}) "
        f"{ref_max:.4f} (ref_max_score). " + describe_stats(stats)
    )
    return Collected(
        episodes=buffers,
        env=env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name=f"IDM, headway 1.5*U({params.z_min:g},{params.z_max:g}) s, noise {params.noise:g}",
        description=description,
        extra={"stats": stats, "reference_best_z": best_z},
    )


RECIPE = Recipe(
    name="tailgate",
    summary="IDM drivers with a random headway per episode (SPLT's toy-car recipe)",
    params=TailgateParams,
    default_episodes=lambda params: 2800,
    default_id=lambda params: default_dataset_id(
        f"tailgate-d{id_part(params.d_mark)}", params, in_stem=("d_mark",)
    ),
    collect=_collect,
    # 14 references x 300 episodes took ~20 s of a ~30 s smoke run
    smoke_params={"ref_episodes": 10},
)
