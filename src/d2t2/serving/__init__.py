"""Deployment: policy bundles (:mod:`~d2t2.bundle`), actions for batches of histories
(:mod:`~d2t2.serving.predict`) and the MLflow pyfunc that serves them
(:mod:`~d2t2.serving.pyfunc_model`, loaded by MLflow from its file)."""

from d2t2.serving.predict import History, Spaces, bundle_spaces, parse_histories, predict_actions

__all__ = ["History", "Spaces", "bundle_spaces", "parse_histories", "predict_actions"]
