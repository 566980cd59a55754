"""A finished pipeline's policy bundle: the modules its method deploys and the manifest that
says how to run them (:mod:`d2t2.serving.bundle`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from d2t2.config.load import to_dict
from d2t2.config.schema import ExperimentConfig
from d2t2.home import config_hash, inside, safe_name
from d2t2.methods import Method
from d2t2.pipeline.dataset import PreparedData


def manifest_for(
    experiment: str,
    cfg: ExperimentConfig,
    method: Method,
    data: PreparedData,
    stage_keys: dict[str, str],
) -> dict[str, Any]:
    store = data.store
    returns = store.episode_returns()
    return {
        "experiment": safe_name(experiment, "experiment name"),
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
    experiment: str,
    cfg: ExperimentConfig,
    method: Method,
    data: PreparedData,
    modules: dict[str, Any],
    stage_keys: dict[str, str],
    home: Path,
    folder: str | None = None,
) -> Path:
    """Write the bundle of ``method.bundle_modules`` under ``home/bundles/<experiment>/<key of
    its stages, evaluation and actor settings>`` (or ``folder``)."""
    from d2t2.serving.bundle import save_bundle

    manifest = manifest_for(experiment, cfg, method, data, stage_keys)
    deployed = {name: modules[name] for name in method.bundle_modules}
    run_key = folder or config_hash(
        stage_keys, to_dict(cfg.evaluation), to_dict(cfg.env), to_dict(cfg.actor)
    )
    return save_bundle(inside(home, "bundles", manifest["experiment"], run_key), deployed, manifest)


__all__ = ["export_bundle", "manifest_for"]
