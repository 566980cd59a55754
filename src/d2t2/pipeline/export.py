"""A finished pipeline's policy bundle: the modules its method deploys and the manifest that
says how to run them (:mod:`d2t2.bundle`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from d2t2.config.load import to_dict
from d2t2.home import config_hash, inside, safe_name
from d2t2.pipeline.context import RunContext


def manifest_for(run: RunContext, stage_keys: dict[str, str]) -> dict[str, Any]:
    cfg, method, data = run.config, run.method, run.data
    store = data.store
    returns = store.episode_returns()
    return {
        "experiment": safe_name(run.experiment, "experiment name"),
        "method": method.name,
        "conditioning": method.token,
        "context_length": cfg.data.context_length,
        "env": to_dict(cfg.env),
        "observation_space": str(store.observation_space),
        "action_space": str(store.action_space),
        "obs_layout": {k: list(v) for k, v in store.obs_layout.items()},
        "dataset": {
            "id": data.dataset_id,
            "digest": data.digest,
            "ref_min_score": store.ref_min_score,
            "ref_max_score": store.ref_max_score,
            "return_max": float(returns.max()),
            "return_mean": float(returns.mean()),
            "episodes": store.num_episodes,
            "steps": store.num_steps,
        },
        "stage_keys": dict(stage_keys),
        # how ours' steering actor acts; no stage read it, so it is not in their keys
        "actor": to_dict(cfg.actor),
        # how each stage was trained; the bundle's weights are fp32 and evaluate in fp32
        "precision": {name: cfg.stages[name].trainer.precision for name in method.stages},
        "config": to_dict(cfg),
    }


def export_bundle(
    run: RunContext,
    modules: dict[str, Any],
    stage_keys: dict[str, str],
    *,
    root: Path | None = None,
    folder: str | None = None,
) -> Path:
    """Write the bundle of the method's ``bundle_modules`` under ``<root, by default the run's
    home>/bundles/<experiment>/<key of its stages, evaluation and actor settings>`` (or
    ``folder``)."""
    from d2t2.bundle import save_bundle

    cfg = run.config
    manifest = manifest_for(run, stage_keys)
    deployed = {name: modules[name] for name in run.method.bundle_modules}
    run_key = folder or config_hash(
        stage_keys, to_dict(cfg.evaluation), to_dict(cfg.env), to_dict(cfg.actor)
    )
    home = run.home if root is None else root
    return save_bundle(inside(home, "bundles", manifest["experiment"], run_key), deployed, manifest)


__all__ = ["export_bundle", "manifest_for"]
