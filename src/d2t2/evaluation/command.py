"""``d2t2 evaluate MODEL``: resolve the model, evaluate it, print and write the results."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from d2t2.errors import ConfigError, D2T2Error

MLFLOW_PREFIXES = ("models:/", "runs:/")


def resolve_model(model: str) -> Path:
    """A local bundle folder, or an MLflow URI downloaded by :mod:`d2t2.tracking` (the only
    module allowed to import mlflow)."""
    if model.startswith(MLFLOW_PREFIXES):
        try:
            from d2t2 import tracking
        except ImportError:
            raise D2T2Error(f"{model}: MLflow URIs need d2t2.tracking.download_model") from None
        return Path(tracking.download_model(model))
    return Path(model)


def parse_env_kwargs(pairs: list[str]) -> dict[str, Any]:
    """``["p=0.8", "map_name=4x4"]`` -> ``{"p": 0.8, "map_name": "4x4"}`` (JSON values where
    they parse, strings otherwise)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--env-kwarg {pair!r} is not KEY=VALUE (example: p=0.8)")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value.strip()
    return out


def parse_grid(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--rtg-grid {text!r}: expected numbers separated by commas") from None


def run(args: argparse.Namespace) -> int:
    from d2t2.bundle import load_bundle
    from d2t2.evaluation import evaluate_bundle, write_results
    from d2t2.pipeline import d2t2_home

    bundle = load_bundle(resolve_model(args.model))
    # Unset options follow the evaluation settings the bundle was trained with.
    configured = (bundle.manifest.get("config") or {}).get("evaluation") or {}
    settings = {
        name: getattr(args, name) if getattr(args, name) is not None else configured.get(name)
        for name in ("episodes", "num_envs", "seed")
    }
    result = evaluate_bundle(
        bundle,
        **{k: v for k, v in settings.items() if v is not None},
        env_id=args.env,
        env_kwargs=parse_env_kwargs(args.env_kwarg),
        rtg_target=args.rtg_target,
        rtg_grid=parse_grid(args.rtg_grid),
        mode=args.mode,
        progress=not args.no_progress,
    )
    name = bundle.manifest.get("experiment") or bundle.path.name
    out = Path(args.out) if args.out else d2t2_home() / "evaluations" / name / result.config_hash
    written = write_results(result, out, plots=not args.no_plots)
    if args.json:
        summary = {**result.to_json(), "model": args.model, "files": written}
        print(json.dumps(summary, sort_keys=True, default=str))
        return 0
    mode = result.config["mode"]
    print(
        f"{name} ({bundle.method}) on {result.config['env_id']}"
        f"{f', {mode} mode' if mode else ''}, config {result.config_hash}"
    )
    for key, value in result.metrics.items():
        print(f"  {key:<24} {value:.6g}")
    for row in result.grid:
        print(f"  rtg target {row['target']:<12.6g} return {row['return_mean']:.6g}")
    print(f"results {out}")
    return 0


__all__ = ["parse_env_kwargs", "resolve_model", "run"]
