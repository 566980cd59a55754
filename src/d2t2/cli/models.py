"""``d2t2 evaluate``, ``d2t2 models ...`` and ``d2t2 worker``: registered policies and their evaluations."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from d2t2.actors.modes import EVALUATION_MODES
from d2t2.cli.common import MLFLOW_PREFIXES, echo, json_flag, print_json_last
from d2t2.config.schema import ActorConfig
from d2t2.errors import ConfigError


def evaluate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL", help="bundle folder or MLflow model URI")
    p.add_argument("--env", default=None, metavar="ID", help="evaluate on another env id")
    p.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="env constructor argument (repeatable), e.g. --env-kwarg p=0.8",
    )
    p.add_argument("--episodes", type=int, default=None, metavar="N")
    p.add_argument("--num-envs", type=int, default=None, metavar="M", help="parallel envs")
    p.add_argument("--seed", type=int, default=None, metavar="S")
    p.add_argument("--rtg-target", type=float, default=None, help="DT: the initial target")
    p.add_argument("--rtg-grid", default=None, metavar="X,Y,...", help="DT(t): best of these")
    p.add_argument(
        "--mode",
        choices=EVALUATION_MODES,
        default="auto",
        help=(
            "window: recompute the last K steps every step (as in training); cache: rolling KV "
            "cache (faster, exact only for 1-layer models); auto (default): window if the "
            "policy or guidance model has more than one layer, else cache"
        ),
    )
    _actor_flag(p)
    p.add_argument("--out", default=None, help="results folder (default under $D2T2_HOME)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    json_flag(p)


def _actor_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--actor",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=(
            "ours: a steering actor setting over the bundle's (repeatable; "
            f"{', '.join(f.name for f in fields(ActorConfig))}), e.g. --actor twin_margin=2; "
            "nothing is retrained"
        ),
    )


def _parse_grid(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--rtg-grid {text!r}: expected numbers separated by commas") from None


def evaluate(args: argparse.Namespace) -> int:
    from d2t2.bundle import load_bundle
    from d2t2.config import parse_overrides
    from d2t2.evaluation import evaluate_bundle, write_results
    from d2t2.home import d2t2_home, inside

    if args.model.startswith(MLFLOW_PREFIXES):
        from d2t2 import tracking

        path = Path(tracking.download_model(args.model))
    else:
        path = Path(args.model)
    bundle = load_bundle(path)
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
        env_kwargs=parse_overrides(args.env_kwarg, "--env-kwarg"),
        rtg_target=args.rtg_target,
        rtg_grid=_parse_grid(args.rtg_grid),
        mode=args.mode,
        actor=parse_overrides(args.actor, "--actor"),
        progress=not args.no_progress,
    )
    name = bundle.manifest.get("experiment") or bundle.path.name
    out = (
        Path(args.out) if args.out else inside(d2t2_home(), "evaluations", name, result.config_hash)
    )
    written = write_results(result, out, plots=not args.no_plots)
    if args.json:
        print_json_last({**result.to_json(), "model": args.model, "files": written})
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


# --- models / worker / sweep -----------------------------------------------------------------


def models_list_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, metavar="NAME", help="only this model")
    json_flag(p)


def models_list(args: argparse.Namespace) -> int:
    from d2t2.tracking import list_versions

    versions = list_versions(args.model)
    if args.json:
        print_json_last([vars(v) for v in versions])
        return 0
    if not versions:
        print("no registered d2t2 models (`d2t2 run EXPERIMENT` registers one)")
    for v in versions:
        evaluations = []
        for key, status in sorted(v.tags.items()):
            if key.startswith("d2t2.eval.") and key.endswith(".status"):
                score = v.tags.get(key.removesuffix("status") + "return_mean")
                evaluations.append(
                    f"{key.split('.')[2]} {status}" + (f" return_mean={score}" if score else "")
                )
        aliases = ",".join(v.aliases) or "-"
        experiment = v.tags.get("d2t2.experiment", "?")
        evaluated = "; ".join(evaluations) or "not evaluated"
        print(f"{v.name:<24} v{v.version:<4} {aliases:<14} {experiment:<20} {evaluated}")
    return 0


def models_promote_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME")
    p.add_argument("version", metavar="VERSION")
    p.add_argument("alias", metavar="ALIAS", help="e.g. champion")


def models_promote(args: argparse.Namespace) -> int:
    from d2t2.tracking import promote

    promote(args.name, args.version, args.alias)
    print(f"{args.name}@{args.alias} -> version {args.version}")
    return 0


def worker_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, metavar="NAME", help="default: every d2t2 model")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--alias", default=None, metavar="A", help="only the version A points at (fixed at start)"
    )
    which.add_argument(
        "--all-versions", action="store_true", help="every version (default: the latest)"
    )
    when = p.add_mutually_exclusive_group()
    when.add_argument("--once", action="store_true", help="one pass, then exit (the default)")
    when.add_argument(
        "--poll", type=float, default=None, metavar="SECONDS", help="a pass every SECONDS"
    )
    p.add_argument("--episodes", type=int, default=None, metavar="N")
    p.add_argument("--num-envs", type=int, default=None, metavar="M", help="parallel envs")
    p.add_argument("--seed", type=int, default=None, metavar="S")
    _actor_flag(p)
    p.add_argument(
        "--promote-best",
        default=None,
        metavar="ALIAS",
        help="after each pass, point ALIAS at each model's best evaluated version",
    )
    p.add_argument(
        "--metric",
        default="return_mean",
        help="what --promote-best maximises (a leading '-' minimises, e.g. -crash_rate)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    json_flag(p)


def worker(args: argparse.Namespace) -> int:
    from d2t2.config import parse_overrides
    from d2t2.worker import run_worker, summary

    outcomes = run_worker(
        model=args.model,
        alias=args.alias,
        all_versions=args.all_versions,
        poll=None if args.once else args.poll,
        episodes=args.episodes,
        num_envs=args.num_envs,
        seed=args.seed,
        actor=parse_overrides(args.actor, "--actor"),
        promote_best=args.promote_best,
        metric=args.metric,
        progress=not args.no_progress,
        echo=echo(args),
    )
    if args.json:
        print_json_last(summary(outcomes))
    return 0
