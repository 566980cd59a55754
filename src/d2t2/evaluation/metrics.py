"""The numbers users read off an evaluation, from per-episode records.

=========================  =====================================================================
metric                     definition
=========================  =====================================================================
``return_mean``, ``_se``   mean undiscounted episode return; standard error = sample std
                           (ddof 1) / sqrt(n), NaN for a single episode (undefined)
``length_mean``            mean episode length (steps)
``normalized_score_mean``  D4RL's ``100 * (R - ref_min) / (ref_max - ref_min)``, per episode, with
 (+ ``_se``)               the dataset's reference scores; only when both exist and differ
``success_rate``           share of ``success`` outcomes, for tasks whose record reports it
``crash_rate``             share of ``crash`` outcomes, likewise
``pct_optimal``            ``100 * success_rate / P*``, where the task's record knows P*, the exact
 (+ ``optimal_success``)   optimal success probability within the time limit (``Task.optimum``)
=========================  =====================================================================

Outcomes and the rate each task reports follow its record (:mod:`d2t2.envs.tasks`, rewards and
termination only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from d2t2.envs.outcomes import episode_outcome, outcome_rates

#: Every metric an evaluation can report (the table above); outcome rates are ``<outcome>_rate``.
METRICS = (
    "episodes",
    "return_mean",
    "return_se",
    "length_mean",
    "normalized_score_mean",
    "normalized_score_se",
    "success_rate",
    "crash_rate",
    "pct_optimal",
    "optimal_success",
    "rtg_target",
)
#: The ones shown in one line (CLI), kept on registry versions (worker) and in sweep tables.
HEADLINE_METRICS = (
    "return_mean",
    "return_se",
    "normalized_score_mean",
    "success_rate",
    "crash_rate",
    "pct_optimal",
)


def is_metric(name: str) -> bool:
    return name in METRICS or name.endswith("_rate")


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std, ddof 1, / sqrt(n)) of ``values``: the one
    definition every table uses. The standard error of a single value is undefined (NaN), as is
    everything about no values."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else math.nan
    return float(x.mean()), se


def normalized_scores(
    returns: Sequence[float], ref_min: float | None, ref_max: float | None
) -> np.ndarray | None:
    """D4RL normalisation (x100); None when a reference is missing or they coincide."""
    if ref_min is None or ref_max is None:
        return None
    lo, hi = float(ref_min), float(ref_max)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi == lo:
        return None
    return 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)


def episode_records(env_id: str, records) -> list[dict]:
    """``EpisodeRecord``s -> the per-episode rows written to episodes.json / .csv."""
    return [
        {
            "episode": r.index,
            "seed": r.seed,
            "return": r.total,
            "length": r.length,
            "terminated": r.terminated,
            "outcome": episode_outcome(env_id, np.asarray(r.rewards), r.terminated),
        }
        for r in records
    ]


def compute_metrics(
    env_id: str,
    records,
    *,
    ref_min: float | None = None,
    ref_max: float | None = None,
    optimal_success: float | None = None,
) -> dict[str, float]:
    """The metrics of the module table from ``EpisodeRecord``s (rewards, terminated, length)."""
    returns = [r.total for r in records]
    metrics: dict[str, float] = {"episodes": float(len(records))}
    metrics["return_mean"], metrics["return_se"] = mean_se(returns)
    metrics["length_mean"] = mean_se([r.length for r in records])[0]
    scores = normalized_scores(returns, ref_min, ref_max)
    if scores is not None:
        metrics["normalized_score_mean"], metrics["normalized_score_se"] = mean_se(scores)
    rates = outcome_rates(
        env_id, [np.asarray(r.rewards) for r in records], np.array([r.terminated for r in records])
    )
    metrics.update(rates)
    if optimal_success is not None and "success_rate" in rates and optimal_success > 0:
        metrics["optimal_success"] = float(optimal_success)
        metrics["pct_optimal"] = 100.0 * rates["success_rate"] / optimal_success
    return metrics


__all__ = [
    "HEADLINE_METRICS",
    "METRICS",
    "compute_metrics",
    "is_metric",
    "episode_records",
    "mean_se",
    "normalized_scores",
]
