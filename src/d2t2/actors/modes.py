"""How the evaluation engine feeds the transformers their context (docs/evaluation.md, "Modes").

* ``"window"`` - every step, each sub-env's last K steps are recomputed as one left-padded
  window batch (:class:`d2t2.actors.StepHistory`): exactly the windows of training
  and of the pipeline's guidance labels (official DT evaluation, batched over sub-envs);
* ``"cache"`` - one step at a time on a rolling KV cache: O(window) per step, identical to
  ``"window"`` for 1-layer models and before the window fills, different afterwards for deeper
  ones (see :mod:`d2t2.nn.transformer`);
* ``"auto"`` (the default) - ``"window"`` if the policy or the guidance model has more than one
  layer, else ``"cache"`` (then the same actions, faster).

Torch-free, so the command line can list the choices without importing the models.
"""

from __future__ import annotations

from typing import Literal

from d2t2.errors import ConfigError

EvaluationMode = Literal["auto", "window", "cache"]
EVALUATION_MODES: tuple[str, ...] = ("auto", "window", "cache")


def resolve_mode(mode: str, *transformers) -> Literal["window", "cache"]:
    """``mode`` with ``"auto"`` resolved for these transformer stages (None entries ignored):
    the window recompute whenever the cache would give other outputs, i.e. some
    ``hparams.n_layer > 1``."""
    if mode not in EVALUATION_MODES:
        raise ConfigError(f"evaluation mode must be one of {EVALUATION_MODES}, got {mode!r}")
    if mode != "auto":
        return mode  # type: ignore[return-value]
    deep = any(int(m.hparams.n_layer) > 1 for m in transformers if m is not None)
    return "window" if deep else "cache"


__all__ = ["EVALUATION_MODES", "EvaluationMode", "resolve_mode"]
