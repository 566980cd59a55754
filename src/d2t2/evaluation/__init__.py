"""Evaluation engine: batched rollouts of a policy bundle over a gymnasium vector env (exact
window recompute, or a faster KV cache: :mod:`d2t2.actors.modes`).

    from d2t2.evaluation import evaluate_bundle, write_results

    result = evaluate_bundle("path/to/bundle", episodes=100, num_envs=10, seed=0)
    write_results(result, "out/")  # metrics.json, episodes.json, episodes.csv, PNG plots

See docs/evaluation.md for the conditioning of each method, the seeding and the metrics.
"""

from d2t2.evaluation.api import EvaluationResult, evaluate_bundle, write_results

__all__ = ["EvaluationResult", "evaluate_bundle", "write_results"]
