"""``evaluate_bundle``: a policy bundle + an environment -> metrics, episodes, plots.

The conditioning of return-conditioned policies (method ``dt``) is chosen here:

* ``rtg_target`` given: that target (``conditioning["mode"] = "target"``);
* else a target grid (``rtg_grid``, or the bundle config's ``evaluation.rtg_targets``): every
  target is evaluated on the same episode seeds and the best mean return wins: the paper's
  DT(t), *tuned on the evaluation environment itself* (an optimistic protocol, reported as
  such: ``mode = "dt(t)"``, the grid's scores in :attr:`EvaluationResult.grid`);
* else DT(m): the dataset's top episode return (manifest ``dataset.return_max``).

``mode`` (:mod:`d2t2.actors.modes`) chooses how the transformers see
their context: ``"window"`` recomputes the last K steps every step (what training and the
guidance labels saw), ``"cache"`` steps a rolling KV cache (faster; identical only for 1-layer
models); ``"auto"`` takes ``"window"`` whenever the two differ (policy or guidance model with
``n_layer > 1``). The resolved mode is part of :attr:`EvaluationResult.config` and its hash.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2t2.actors.modes import EvaluationMode
from d2t2.envs.make import make_env_fn
from d2t2.envs.tasks import task_of
from d2t2.errors import ConfigError, ModelError
from d2t2.evaluation.metrics import compute_metrics, episode_records
from d2t2.home import atomic_path, atomic_write_json, config_hash

# The actors and the rollout engine (torch) are imported where an evaluation runs: the metrics
# and this module's types load without torch (the worker's and the sweep report's tables).

#: Bumped when the engine's semantics change, so old and new results never share a hash.
#: 2: window recompute ("mode") is the default for transformers with n_layer > 1.
ENGINE_VERSION = 2


@dataclass
class EvaluationResult:
    metrics: dict[str, float]
    episodes: list[dict[str, Any]]
    config: dict[str, Any]
    config_hash: str
    #: DT(t) only: [{"target", "return_mean", "return_se"}] for every target of the grid
    grid: list[dict[str, float]] = field(default_factory=list)
    #: per-episode flat observations (T+1, obs_dim) and D2T2 guidance (T, obs_dim), for plots
    traces: list[dict[str, Any]] = field(default_factory=list, repr=False)
    #: task facts the plots need (the task record's ``facts`` of the env, obs layout, method)
    task: dict[str, Any] = field(default_factory=dict, repr=False)

    def to_json(self) -> dict[str, Any]:
        return {
            "metrics": self.metrics,
            "config": self.config,
            "config_hash": self.config_hash,
            "grid": self.grid,
        }


def _load(bundle_or_path):
    from d2t2.bundle import Bundle, load_bundle

    if isinstance(bundle_or_path, Bundle):
        return bundle_or_path
    return load_bundle(bundle_or_path)


def _conditioning(bundle, rtg_target, rtg_grid) -> dict[str, Any]:
    """What conditions the policy: see the module docstring."""
    policy = bundle.modules.get("policy")
    kind = "actor" if policy is None else policy.conditioning
    if kind != "rtg":
        return {"kind": kind}
    if rtg_target is not None:
        return {"kind": "rtg", "mode": "target", "targets": [float(rtg_target)]}
    grid = rtg_grid
    if grid is None:
        grid = (bundle.manifest.get("config") or {}).get("evaluation", {}).get("rtg_targets")
    if grid:
        return {"kind": "rtg", "mode": "dt(t)", "targets": [float(x) for x in grid]}
    top = (bundle.manifest.get("dataset") or {}).get("return_max")
    if top is None or not math.isfinite(float(top)):
        raise ModelError(
            f"{bundle.path}: DT(m) needs the dataset's top return (manifest dataset.return_max); "
            "pass rtg_target or rtg_grid"
        )
    return {"kind": "rtg", "mode": "dt(m)", "targets": [float(top)]}


def _env_settings(bundle, env_id, env_kwargs) -> tuple[str, dict[str, Any], int | None]:
    env = bundle.env or {}
    same = env_id is None or env_id == env.get("id")
    resolved_id = env.get("id") if env_id is None else env_id
    if not resolved_id:
        raise ModelError(f"{bundle.path}: the manifest names no env id; pass env_id")
    kwargs = {**(env.get("kwargs") or {}), **(env_kwargs or {})} if same else dict(env_kwargs or {})
    return resolved_id, kwargs, env.get("max_episode_steps") if same else None


def evaluate_bundle(
    bundle_or_path,
    *,
    episodes: int = 100,
    num_envs: int = 10,
    seed: int = 0,
    env_id: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    rtg_target: float | None = None,
    rtg_grid: Sequence[float] | None = None,
    mode: EvaluationMode = "auto",
    actor: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> EvaluationResult:
    """Roll the bundle's policy out for exactly ``episodes`` episodes on ``num_envs`` parallel
    sub-environments of its env (or ``env_id``), seeded from ``seed``; see docs/evaluation.md.
    ``actor`` overrides the steering actor's settings the bundle recorded (ours only: ``{name:
    value}`` of :class:`d2t2.config.ActorConfig`); nothing is retrained."""
    from d2t2.actors import bundle_method, bundle_mode, make_actor

    if int(episodes) < 1 or int(num_envs) < 1:
        raise ConfigError(f"episodes and num_envs must be >= 1, got {episodes} and {num_envs}")
    episodes = int(episodes)
    num_envs = min(int(num_envs), episodes)
    bundle = _load(bundle_or_path)
    resolved_id, kwargs, max_steps = _env_settings(bundle, env_id, env_kwargs)
    conditioning = _conditioning(bundle, rtg_target, rtg_grid)
    resolved_mode = bundle_mode(bundle, mode)
    settings = _steering_settings(bundle, bundle_method(bundle).actor == "steering", actor)
    config = {
        "engine": ENGINE_VERSION,
        "episodes": episodes,
        "num_envs": num_envs,
        "seed": int(seed),
        "env_id": resolved_id,
        "env_kwargs": kwargs,
        "max_episode_steps": max_steps,
        "conditioning": conditioning,
        "mode": resolved_mode,
    }
    if settings is not None:
        config["actor"] = dataclasses.asdict(settings)
    make = make_env_fn(resolved_id, kwargs, max_steps)
    env = _probe(make, bundle, resolved_id)
    targets = config["conditioning"].get("targets", [None])

    def new_actor(target):
        return make_actor(bundle, num_envs, target, mode, settings)

    with _progress(progress, episodes * len(targets)) as advance:
        runs = _roll_out(make, config, env, new_actor, advance)
    dataset = bundle.manifest.get("dataset") or {}
    scored = [
        (
            target,
            records,
            compute_metrics(
                resolved_id,
                records,
                ref_min=dataset.get("ref_min_score"),
                ref_max=dataset.get("ref_max_score"),
                optimal_success=env.optimum,
            ),
        )
        for target, records in runs
    ]
    return _result(bundle, config, scored, env.facts)


def _steering_settings(bundle, steering: bool, actor: Mapping[str, Any] | None):
    """The steering actor's settings, the bundle's with ``actor`` over them; None for the
    methods without one (which refuse ``actor``)."""
    if actor and not steering:
        raise ConfigError(f"actor settings steer ours only; {bundle.method} has no steering actor")
    return bundle.actor.with_overrides(actor or {}) if steering else None


@dataclass
class _ProbedEnv:
    """What one made env tells the evaluation before any rollout."""

    obs_adapter: Any
    act_adapter: Any
    #: the task record's exact optimal success probability, None where it has none
    optimum: float | None
    #: the task record's facts for the plots
    facts: dict[str, Any]


def _probe(make, bundle, env_id: str) -> _ProbedEnv:
    from d2t2.actors import action_spec_of, obs_dim_of
    from d2t2.evaluation.rollout import ActionAdapter, ObservationAdapter

    probe = make()
    try:
        record = task_of(env_id)
        return _ProbedEnv(
            ObservationAdapter(
                probe.observation_space, bundle.manifest.get("obs_layout"), obs_dim_of(bundle)
            ),
            ActionAdapter(probe.action_space, *action_spec_of(bundle)),
            record.optimum(probe) if record is not None else None,
            dict(record.facts(probe)) if record is not None else {},
        )
    finally:
        probe.close()


def _roll_out(make, config, env: _ProbedEnv, new_actor, advance):
    """``[(target, episode records)]``: every target of the conditioning, each with a fresh
    ``new_actor(target)``, on the same episode seeds."""
    from d2t2.evaluation.rollout import make_vector_env, run_episodes

    runs = []
    envs = make_vector_env(make, config["num_envs"])
    try:
        for target in config["conditioning"].get("targets", [None]):
            records = run_episodes(
                envs,
                new_actor(target),
                env.obs_adapter,
                env.act_adapter,
                episodes=config["episodes"],
                seed=config["seed"],
                on_episode=lambda _rec: advance(),
            )
            runs.append((target, records))
    finally:
        envs.close()
    return runs


def _result(bundle, config, scored, facts) -> EvaluationResult:
    """The result of the best-scoring target (DT(t): best mean return, the first on ties)."""
    best = max(range(len(scored)), key=lambda i: (scored[i][2]["return_mean"], -i))
    target, records, metrics = scored[best]
    grid = []
    if config["conditioning"].get("mode") == "dt(t)":
        grid = [
            {"target": t, "return_mean": m["return_mean"], "return_se": m["return_se"]}
            for t, _, m in scored
        ]
    if target is not None:
        metrics["rtg_target"] = float(target)
    task = {"obs_layout": bundle.manifest.get("obs_layout"), "method": bundle.method, **facts}
    rows = episode_records(config["env_id"], records)
    traces = [
        {"observations": r.observations, "guidance": r.guidance, "outcome": e["outcome"]}
        for r, e in zip(records, rows, strict=True)
    ]
    return EvaluationResult(
        metrics=metrics,
        episodes=rows,
        config=config,
        config_hash=config_hash(config),
        grid=grid,
        traces=traces,
        task=task,
    )


class _progress:
    """A rich progress bar over finished episodes (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self.bar = None

    def __enter__(self):
        if not self.enabled:
            return lambda: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        self.bar = Progress(
            "evaluating", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=True
        )
        self.bar.start()
        task = self.bar.add_task("episodes", total=self.total)
        return lambda: self.bar.advance(task)

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()


def write_results(
    result: EvaluationResult, out_dir: str | os.PathLike[str], plots: bool = True
) -> dict[str, Path]:
    """Write metrics.json, episodes.json, episodes.csv and (``plots``) the PNG plots into
    ``out_dir``; returns name -> path of everything written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    written["metrics"] = atomic_write_json(out / "metrics.json", result.to_json())
    written["episodes"] = atomic_write_json(out / "episodes.json", result.episodes)
    written["episodes_csv"] = out / "episodes.csv"
    columns = ["episode", "seed", "return", "length", "terminated", "outcome"]
    with atomic_path(written["episodes_csv"]) as tmp, tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(result.episodes)
    if plots:
        from d2t2.evaluation.plots import write_plots

        written.update(write_plots(result, out))
    return written


__all__ = ["ENGINE_VERSION", "EvaluationResult", "evaluate_bundle", "write_results"]
