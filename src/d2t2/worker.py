"""``d2t2 worker``: evaluate registered policy versions that have no result yet.

A result belongs to a (version, evaluation config) pair; the config (episodes, parallel envs,
seed) is named by its hash ``h``. Who evaluates a pair is decided by a **claim**
(:mod:`d2t2.tracking.evaluation_runs`): a param ``d2t2.claim.<model>.v<version>.<h>.<n>`` on
the version's source run naming the claimant's evaluation run. Params are immutable, so of the
workers that claim attempt ``n`` at once the database lets exactly one win; the others read the
winner back, delete their own run and leave the pair (``busy``). The worker also keeps a summary on the
version, as tags::

    d2t2.eval.<h>.status    running | done | failed
    d2t2.eval.<h>.run_id    the evaluation run (experiment ``d2t2-evaluation``)
    d2t2.eval.<h>.worker    host:pid of the claimant, and .claimed its unix time
    d2t2.eval.<h>.error     why the version failed (files missing, not a d2t2 model, pickles)
    d2t2.eval.<h>.<metric>  headline metrics (return_mean, success_rate, ...), and .config

The evaluation runs and the claims are the source of truth and the tags a summary, so every
crash point ends with exactly one FINISHED run per (version, h):

* a run is marked FINISHED only after its metrics and files are logged, and the ``done`` tags are
  written after that; a worker killed in between leaves a FINISHED run that the next pass
  adopts (it fills the tags from the run) instead of evaluating again;
* only the run of the latest claim is ever judged: if it is still RUNNING and its claimant is
  dead (same host, no such process) or the claim is older than ``stale_after``, that run is
  marked FAILED ("abandoned") and the next attempt is claimed; a live claimant is left alone
  (``busy``); a run that ended FAILED without the version being refused is retried the same way.

A version is never loaded through MLflow (``mlflow.pyfunc.load_model`` would unpickle a
cloudpickled model): the worker downloads its files, refuses any pickle, reads the bundle's JSON
manifest and safetensors (:func:`d2t2.tracking.fetch_model`), and hands the bundle folder to
the evaluation engine. A refused version is marked ``failed`` with the reason and the worker
goes on with the others.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import socket
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2t2 import tracking
from d2t2.bundle import load_bundle
from d2t2.config import ActorConfig, EvaluationConfig
from d2t2.errors import ConfigError, D2T2Error, ModelError, TrackingError
from d2t2.evaluation import evaluate_bundle, write_results
from d2t2.evaluation.metrics import HEADLINE_METRICS
from d2t2.home import config_hash
from d2t2.tracking import VersionRef

#: the metrics kept on a version as tags (the evaluation engine's headline list)
HEADLINE = HEADLINE_METRICS
STALE_AFTER_S = 6 * 3600.0


@dataclass(frozen=True)
class EvaluationSettings:
    """The evaluation config a worker evaluates under (defaults: :class:`EvaluationConfig`)."""

    episodes: int = EvaluationConfig.episodes
    num_envs: int = EvaluationConfig.num_envs
    seed: int = EvaluationConfig.seed
    #: ours' steering actor settings over each bundle's own, ``((name, value), ...)``
    actor: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.num_envs < 1:
            raise ConfigError("evaluation needs at least one episode and one environment")

    def record(self) -> dict[str, Any]:
        """The settings as logged and hashed: without ``actor`` when none is given, so a result
        from before actor settings keeps its hash."""
        fields = dataclasses.asdict(self)
        if not self.actor:
            del fields["actor"]
        return fields

    @property
    def hash(self) -> str:
        return config_hash("d2t2-evaluation", self.record())


def resolve_settings(version_tags: dict[str, str], overrides: dict[str, Any]) -> EvaluationSettings:
    """The worker's options where given, else the evaluation config the version was trained
    with (as ``d2t2 evaluate`` does), else the :class:`EvaluationConfig` defaults; ``actor``
    settings only where given (a bundle's own are in its manifest)."""
    try:
        trained = json.loads(version_tags.get(tracking.EVALUATION_CONFIG, "{}"))
    except json.JSONDecodeError:
        trained = {}
    values = {}
    for name in ("episodes", "num_envs", "seed"):
        given = overrides.get(name)
        if given is None:
            given = trained.get(name, getattr(EvaluationConfig, name))
        values[name] = int(given)
    actor = tuple(sorted((overrides.get("actor") or {}).items()))
    return EvaluationSettings(**values, actor=actor)


@dataclass
class Outcome:
    ref: VersionRef
    state: str  # evaluated | done (already) | failed | refused (failed before) | busy
    run_id: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    error: str | None = None


class _Keys:
    """The version tag names of one evaluation config."""

    def __init__(self, eval_hash: str) -> None:
        self.prefix = p = f"d2t2.eval.{eval_hash}."
        self.status, self.run_id, self.worker = p + "status", p + "run_id", p + "worker"
        self.claimed, self.error, self.config = p + "claimed", p + "error", p + "config"


def run_worker(
    *,
    model: str | None = None,
    alias: str | None = None,
    all_versions: bool = False,
    poll: float | None = None,
    episodes: int | None = None,
    num_envs: int | None = None,
    seed: int | None = None,
    actor: dict[str, Any] | None = None,
    promote_best: str | None = None,
    metric: str = "return_mean",
    progress: bool = False,
    stale_after: float = STALE_AFTER_S,
    echo: Callable[[str], None] = print,
    max_passes: int | None = None,
) -> list[Outcome]:
    """One pass over the versions (``poll=None``), or a pass every ``poll`` seconds until
    interrupted (or ``max_passes``). Returns the outcomes of the last pass. ``actor``: ours'
    steering actor settings over each bundle's (other methods' versions evaluate without them,
    under the same settings hash)."""
    if alias is not None and all_versions:
        raise ConfigError("--alias and --all-versions exclude each other")
    if actor:
        ActorConfig().with_overrides(actor)  # a bad name fails before any version
    overrides = {"episodes": episodes, "num_envs": num_envs, "seed": seed, "actor": actor}
    tracking.check_reachable()
    # An alias is resolved once, here: moving it later (even by --promote-best) changes
    # nothing for this worker.
    fixed = tracking.resolve_versions(model, alias, all_versions) if alias is not None else None
    passes = 0
    while True:
        refs = fixed if fixed is not None else tracking.resolve_versions(model, None, all_versions)
        outcomes = [evaluate_version(ref, overrides, progress, stale_after, echo) for ref in refs]
        if promote_best:
            names = sorted({r.name for r in refs})
            promote_best_version(names, overrides, promote_best, metric, echo)
        passes += 1
        if poll is None or (max_passes is not None and passes >= max_passes):
            return outcomes
        time.sleep(poll)


def evaluate_version(
    ref: VersionRef,
    overrides: dict[str, Any] | None = None,
    progress: bool = False,
    stale_after: float = STALE_AFTER_S,
    echo: Callable[[str], None] = print,
) -> Outcome:
    """Bring one (version, evaluation settings) pair to exactly one result (see the module
    docstring)."""
    tags = tracking.version_tags(ref)
    settings = resolve_settings(tags, overrides or {})
    h = settings.hash
    keys = _Keys(h)
    # Claims before runs: a claim names a run created before it, so every claim read here has
    # its run in the list below (the other order could miss a run that was claimed between).
    claims = tracking.claims(ref, h)
    runs = tracking.evaluation_runs(ref, h)
    current = claims[-1] if claims else None
    claimed_run = next((r for r in runs if current and r.run_id == current.run_id), None)
    if current is not None and claimed_run is None:  # not found by the search: ask for it
        claimed_run = tracking.evaluation_run(current.run_id)
        runs += [claimed_run] if claimed_run is not None else []
    finished = [r for r in runs if r.status == "FINISHED"]
    if finished:
        # The claimed run if it finished; else the oldest (a result from before claims).
        result = next((r for r in finished if current and r.run_id == current.run_id), finished[0])
        claimant_at_work = (
            current is not None
            and current.run_id == result.run_id
            and current.gone(stale_after) is None
        )
        stale_tags = tags.get(keys.status) != "done" or tags.get(keys.run_id) != result.run_id
        if stale_tags and not claimant_at_work:
            # Killed after FINISHED but before the tags: adopt the complete run. (A live
            # claimant is about to write them itself.)
            tracking.set_version_tags(
                ref, _done_tags(keys, result.run_id, result.metrics, settings)
            )
        echo(f"{ref}: already evaluated under {h} (run {result.run_id})")
        return Outcome(ref, "done", result.run_id, result.metrics)
    refusal = _refusal(tags, keys, claimed_run)
    if refusal is not None:
        echo(f"{ref}: failed before under {h}: {refusal}")
        return Outcome(ref, "refused", tags.get(keys.run_id), error=refusal)
    if claimed_run is not None and claimed_run.status in ("RUNNING", "SCHEDULED"):
        gone = current.gone(stale_after)
        if gone is None:
            echo(f"{ref}: being evaluated by {current.worker}")
            return Outcome(ref, "busy", current.run_id)
        reason = f"abandoned: {gone} (claim {current.attempt})"
        tracking.end_run(claimed_run.run_id, "FAILED", reason)
    attempt = current.attempt + 1 if current is not None else 1
    return _claim_and_evaluate(ref, settings, keys, attempt, progress, echo)


def _refusal(tags: dict[str, str], keys: _Keys, claimed_run) -> str | None:
    """Why the version was refused under these settings, or None. The version's tags say so
    once its claimant wrote them; the claimed run says so as soon as it ended FAILED with a
    reason that is not abandonment (the reason is tagged before the run is ended)."""
    if tags.get(keys.status) == "failed":
        return tags.get(keys.error, "")
    if claimed_run is not None and claimed_run.status == "FAILED":
        reason = claimed_run.tags.get(tracking.ERROR, "")
        if reason and not reason.startswith("abandoned"):
            return reason
    return None


def _claim_and_evaluate(
    ref: VersionRef,
    settings: EvaluationSettings,
    keys: _Keys,
    attempt: int,
    progress: bool,
    echo,
) -> Outcome:
    me = _identity()
    run_id = tracking.start_evaluation_run(
        ref, settings.hash, settings.record(), {"d2t2.worker": me}
    )
    try:
        held = tracking.claim(ref, settings.hash, attempt, run_id)
    except ModelError as err:  # the version cannot hold a claim: nothing to evaluate it by
        return _failed(ref, keys, run_id, str(err), echo)
    if held.run_id != run_id:
        tracking.delete_run(run_id)
        echo(f"{ref}: claimed by {held.worker} at the same time; leaving it")
        return Outcome(ref, "busy", held.run_id)
    # Tags are written one by one, in this order: the status goes last, so a reader that sees
    # "running" also sees who claimed it and when.
    claim = {keys.run_id: run_id, keys.worker: me, keys.claimed: f"{held.claimed:.0f}"}
    tracking.set_version_tags(ref, {**claim, keys.status: "running"})
    echo(f"{ref}: evaluating under {settings.hash} ({settings.episodes} episodes), run {run_id}")
    try:
        with tempfile.TemporaryDirectory(prefix="d2t2-worker-") as tmp:
            bundle = tracking.fetch_model(ref.uri, Path(tmp) / "model")
            out_dir = Path(tmp) / "results"
            out_dir.mkdir()
            metrics, engine_hash = _evaluate(bundle, settings, out_dir, progress)
            tracking.finish_evaluation_run(
                run_id, ref, metrics, out_dir, {"d2t2.engine_config_hash": engine_hash}
            )
    except TrackingError:
        raise  # the server, not the version: leave the claim for the next pass to redo
    except Exception as err:  # noqa: BLE001 - any failure of this version; carry on with others
        reason = str(err).strip() or type(err).__name__
        if not isinstance(err, D2T2Error):
            reason = f"{type(err).__name__}: {reason}"
            echo(traceback.format_exc())
        return _failed(ref, keys, run_id, reason, echo)
    tracking.set_version_tags(ref, _done_tags(keys, run_id, metrics, settings))
    echo(f"{ref}: done, " + ", ".join(f"{k} {metrics[k]:.4g}" for k in HEADLINE if k in metrics))
    return Outcome(ref, "evaluated", run_id, metrics)


def _failed(ref: VersionRef, keys: _Keys, run_id: str, reason: str, echo) -> Outcome:
    tracking.end_run(run_id, "FAILED", reason)
    tracking.set_version_tags(
        ref, {keys.run_id: run_id, keys.error: reason[:5000], keys.status: "failed"}
    )
    echo(f"{ref}: failed: {reason}")
    return Outcome(ref, "failed", run_id, error=reason)


def _evaluate(
    bundle: Path, settings: EvaluationSettings, out_dir: Path, progress: bool
) -> tuple[dict[str, float], str]:
    """Run the evaluation engine; its numeric metrics and config hash. Files go to out_dir."""
    from d2t2.actors import bundle_method  # loads torch: importing the worker stays light

    loaded = load_bundle(bundle)
    steering = bundle_method(loaded).actor == "steering"
    result = evaluate_bundle(
        loaded,
        episodes=settings.episodes,
        num_envs=settings.num_envs,
        seed=settings.seed,
        actor=dict(settings.actor) if steering else None,
        progress=progress,
    )
    write_results(result, out_dir)
    config_file = out_dir / "evaluation_config.json"
    if not config_file.exists():
        config_file.write_text(json.dumps(result.config, indent=2, sort_keys=True, default=str))
    metrics = {
        k: float(v)
        for k, v in result.metrics.items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }
    return metrics, str(result.config_hash)


def _done_tags(
    keys: _Keys, run_id: str, metrics: dict[str, float], settings: EvaluationSettings
) -> dict[str, str]:
    tags = {
        keys.run_id: run_id,
        keys.error: "",
        keys.config: json.dumps(settings.record(), sort_keys=True),
    }
    tags.update({keys.prefix + k: f"{metrics[k]:.6g}" for k in HEADLINE if k in metrics})
    tags[keys.status] = "done"  # last: "done" implies the results are already on the version
    return tags


def _identity() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def promote_best_version(
    names: Sequence[str],
    overrides: dict[str, Any],
    alias: str,
    metric: str = "return_mean",
    echo: Callable[[str], None] = print,
) -> dict[str, str]:
    """Point ``alias`` of each model at its version with the best ``metric``, each version
    scored under the settings the worker evaluates it with (a leading ``-`` picks the lowest,
    e.g. ``-crash_rate``). Returns model -> chosen version."""
    lowest = metric.startswith("-")
    name_of_metric = metric.lstrip("-")
    chosen = {}
    for name in names:
        scored = []
        for info in tracking.list_versions(name):
            keys = _Keys(resolve_settings(info.tags, overrides).hash)
            value = info.tags.get(keys.prefix + name_of_metric)
            if info.tags.get(keys.status) == "done" and value is not None:
                with contextlib.suppress(ValueError):
                    score = float(value)
                    if not math.isnan(score):
                        scored.append((-score if lowest else score, int(info.version)))
        if not scored:
            echo(f"{name}: no evaluated version has {name_of_metric}; {alias} unchanged")
            continue
        best = str(max(scored)[1])  # ties go to the newer version
        chosen[name] = best
        if tracking.get_alias(name, alias) != best:
            tracking.set_alias(name, alias, best)
            echo(f"{name}: {alias} -> version {best} ({name_of_metric})")
    return chosen


def summary(outcomes: Sequence[Outcome]) -> list[dict[str, Any]]:
    return [
        {
            "model": o.ref.name,
            "version": o.ref.version,
            "state": o.state,
            "run_id": o.run_id,
            "metrics": o.metrics,
            "error": o.error,
        }
        for o in outcomes
    ]
