"""The ``d2t2`` command line: one table of subcommands (:data:`COMMANDS`).

Each entry names the subcommand, its help, the function that declares its arguments and its
handler. Parsers are cheap to build (``--help`` is instant); a handler imports what it needs only
when it runs. Expected errors (:class:`d2t2.errors.D2T2Error`) print one line on stderr and exit
with code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from d2t2.errors import ConfigError, run_guarded
from d2t2.evaluation.modes import EVALUATION_MODES

MLFLOW_PREFIXES = ("models:/", "runs:/")


def print_json_last(obj: object) -> None:
    """Print one JSON object as the last line of stdout (what ``--json`` promises)."""
    print(json.dumps(obj, sort_keys=True, default=str))


def describe_metrics(metrics: dict[str, float]) -> str:
    """One line of the headline evaluation metrics, for people."""
    parts = [f"return {metrics['return_mean']:.3g} ± {metrics['return_se']:.2g}"]
    if "normalized_score_mean" in metrics:
        parts.append(f"normalised {metrics['normalized_score_mean']:.3g}")
    for rate in ("success_rate", "crash_rate"):
        if rate in metrics:
            parts.append(f"{rate.split('_')[0]} {metrics[rate]:.1%}")
    if "pct_optimal" in metrics:
        parts.append(f"{metrics['pct_optimal']:.0f}% of optimal")
    return ", ".join(parts)


def _echo(args: argparse.Namespace) -> Callable[[str], None]:
    """Progress lines go to stderr when stdout is reserved for ``--json``."""
    return (lambda line: print(line, file=sys.stderr)) if args.json else print


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object as the last line"
    )


# --- data ------------------------------------------------------------------------------------


def _data_info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="SOURCE", help="a Minari dataset id or a path to an .npz")
    _json_flag(p)


def _data_info(args: argparse.Namespace) -> int:
    from d2t2.data.info import describe, render_summary

    summary = describe(args.source)
    if args.json:
        print_json_last(summary)
    else:
        render_summary(summary)
    return 0


def _data_make_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("recipe", metavar="RECIPE", help="frozenlake | tailgate | pointmaze | gambling")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="recipe parameters")
    p.add_argument("--id", default=None, help="dataset id (default: derived from the recipe)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--episodes", type=int, default=None, help="number of episodes")
    p.add_argument("--force", action="store_true", help="replace an existing local dataset")


def _data_make(args: argparse.Namespace) -> int:
    from d2t2.collect import make_dataset
    from d2t2.config import parse_overrides

    dataset_id = make_dataset(
        args.recipe,
        dataset_id=args.id,
        seed=args.seed,
        episodes=args.episodes,
        overrides=parse_overrides(args.overrides, "recipe parameter"),
        force=args.force,
    )
    print(dataset_id)
    return 0


# --- configs ---------------------------------------------------------------------------------


def _configs_list_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", nargs="?", default=None, help="env | data | stage | experiment")
    _json_flag(p)


def _configs_list(args: argparse.Namespace) -> int:
    from d2t2.config import list_configs

    listing = list_configs(args.kind)
    if args.json:
        print_json_last(listing)
        return 0
    for kind, names in listing.items():
        print(f"{kind} ({len(names)}):")
        for name in names:
            print(f"  {name}")
    return 0


def _configs_show_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME")
    p.add_argument("--kind", default=None, help="disambiguate when names clash")
    p.add_argument(
        "--resolved", action="store_true", help="compose extends/references, validate, print"
    )


def _configs_show(args: argparse.Namespace) -> int:
    from d2t2.config import config_text, find_kind, load_named, to_yaml

    kind = args.kind or find_kind(args.name)
    if args.resolved:
        print(to_yaml(load_named(kind, args.name)), end="")
    else:
        print(config_text(kind, args.name), end="")
    return 0


# --- fit / run / evaluate --------------------------------------------------------------------


def _fit_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("args", nargs=argparse.REMAINDER)


def _fit(args: argparse.Namespace) -> int:
    from d2t2.fit import run_fit_cli

    return run_fit_cli(args.args)


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", metavar="EXPERIMENT", help="e.g. frozenlake-d2t2")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--smoke", action="store_true", help="a few steps per stage, a small dataset")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    _json_flag(p)


def _run(args: argparse.Namespace) -> int:
    from d2t2.pipeline import run_pipeline
    from d2t2.tracking import check_reachable

    check_reachable()  # an unreachable tracking server fails now, not after training
    result = run_pipeline(
        args.experiment, args.overrides, smoke=args.smoke, progress=not args.no_progress
    )
    summary = {
        "experiment": result.experiment,
        "method": result.method.name,
        "dataset": result.dataset_id,
        "dataset_digest": result.dataset_digest,
        "stages": {
            name: {"cached": r.cached, "key": r.key, "directory": str(r.directory)}
            for name, r in result.stages.items()
        },
        "bundle": str(result.bundle_path),
    }
    tracked = result.tracking
    registered = tracked.registered if tracked else None
    if tracked:
        summary["mlflow"] = {"tracking_uri": tracked.uri, "run_id": tracked.run_id}
    if registered:
        summary["registered_model"] = {"name": registered.name, "version": registered.version}
    if result.evaluation is not None:
        summary["evaluation"] = {
            "metrics": result.evaluation.metrics,
            "directory": str(result.evaluation_dir),
        }
    if args.json:
        print_json_last(summary)
        return 0
    print(f"method {result.method.name}: {result.method.summary}")
    for name, r in result.stages.items():
        state = "cached" if r.cached else "trained"
        print(f"stage {name:<9} {state:<8} {r.directory}")
    print(f"bundle {result.bundle_path}")
    if result.evaluation is not None:
        print(f"evaluation {describe_metrics(result.evaluation.metrics)}")
        print(f"evaluation results {result.evaluation_dir}")
    if tracked:
        print(f"mlflow run {tracked.run_id} at {tracked.uri}")
    if registered:
        print(f"registered model {registered.name} version {registered.version}")
    return 0


def _evaluate_args(p: argparse.ArgumentParser) -> None:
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
    _json_flag(p)


def _actor_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--actor",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=(
            "ours: a steering actor setting over the bundle's (repeatable; select, min_prob, "
            "action_min_prob, q_margin), e.g. --actor q_margin=0.02; nothing is retrained"
        ),
    )


def _parse_grid(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--rtg-grid {text!r}: expected numbers separated by commas") from None


def _evaluate(args: argparse.Namespace) -> int:
    from d2t2.config import parse_overrides
    from d2t2.evaluation import evaluate_bundle, write_results
    from d2t2.home import d2t2_home, inside
    from d2t2.serving.bundle import load_bundle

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


def _models_list_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=None, metavar="NAME", help="only this model")
    _json_flag(p)


def _models_list(args: argparse.Namespace) -> int:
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


def _models_promote_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", metavar="NAME")
    p.add_argument("version", metavar="VERSION")
    p.add_argument("alias", metavar="ALIAS", help="e.g. champion")


def _models_promote(args: argparse.Namespace) -> int:
    from d2t2.tracking import promote

    promote(args.name, args.version, args.alias)
    print(f"{args.name}@{args.alias} -> version {args.version}")
    return 0


def _worker_args(p: argparse.ArgumentParser) -> None:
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
    _json_flag(p)


def _worker(args: argparse.Namespace) -> int:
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
        echo=_echo(args),
    )
    if args.json:
        print_json_last(summary(outcomes))
    return 0


def _sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sweep_file", metavar="SWEEP_FILE", help="a sweep file, or a name in sweeps/ (e.g. smoke)"
    )
    p.add_argument(
        "--address", default=None, metavar="ADDR", help="an existing Ray cluster (default: local)"
    )
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume", action="store_true", help="continue an interrupted sweep (Tuner.restore)"
    )
    again.add_argument(
        "--fresh", action="store_true", help="discard an earlier run of this sweep, start over"
    )
    p.add_argument("--max-concurrent", type=int, default=None, metavar="N", help="trials at once")
    _json_flag(p)


def _sweep(args: argparse.Namespace) -> int:
    from d2t2.sweep import load_sweep, run_sweep

    spec = load_sweep(args.sweep_file)  # every check of the file runs before Ray starts
    outcome = run_sweep(
        spec,
        address=args.address,
        resume=args.resume,
        fresh=args.fresh,
        max_concurrent=args.max_concurrent,
        echo=_echo(args),
    )
    if args.json:
        print_json_last(
            {
                "sweep": spec.name,
                "parent_run_id": outcome.parent_run_id,
                "trials": len(outcome.rows),
                "failed": [
                    {"trial_id": r["trial_id"], "error": r["error"]} for r in outcome.errors
                ],
                "interrupted": outcome.interrupted,
                "elapsed_s": outcome.elapsed_s,
                "files": {k: str(v) for k, v in outcome.files.items()},
            }
        )
    else:
        print(outcome.markdown)
        for name, path in outcome.files.items():
            print(f"{name}: {path}")
        print(f"mlflow parent run {outcome.parent_run_id}")
    if outcome.interrupted:
        print(f"d2t2: sweep {spec.name} interrupted; continue it with --resume", file=sys.stderr)
        return 130
    return 1 if outcome.errors else 0


# --- the table -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    path: tuple[str, ...]  # ("data", "info") is `d2t2 data info`
    help: str
    arguments: Callable[[argparse.ArgumentParser], None] | None
    handler: Callable[[argparse.Namespace], int]
    description: str | None = None
    #: the rest of the command line goes to the handler unparsed (LightningCLI parses it)
    passthrough: bool = False


#: Groups of subcommands (``d2t2 data ...``) and their help.
GROUPS = {
    "data": "inspect and make datasets",
    "configs": "list and show the named configs in conf/",
    "models": "list registered policies, point an alias at a version",
}

COMMANDS = (
    Command(
        ("data", "info"),
        "describe a dataset: episodes, steps, returns, lengths, spaces",
        _data_info_args,
        _data_info,
        "Describe a Minari dataset id or an .npz file of flat per-step arrays.",
    ),
    Command(
        ("data", "make"),
        "generate a local Minari dataset from a recipe",
        _data_make_args,
        _data_make,
        "Generate a local Minari dataset from a recipe (frozenlake, tailgate, pointmaze, "
        "gambling). Extra key=value pairs set recipe parameters, e.g. "
        "`d2t2 data make frozenlake p=0.6`.",
    ),
    Command(
        ("configs", "list"),
        "list configs, optionally of one kind",
        _configs_list_args,
        _configs_list,
    ),
    Command(
        ("configs", "show"),
        "print a config (--resolved: composed)",
        _configs_show_args,
        _configs_show,
    ),
    Command(
        ("fit",),
        "train one stage with LightningCLI (`d2t2 fit --help` lists its options)",
        _fit_args,
        _fit,
        passthrough=True,
    ),
    Command(
        ("run",),
        "run a named experiment end to end (dataset, every stage, bundle, evaluation)",
        _run_args,
        _run,
        "Run the pipeline of a named experiment (`d2t2 configs list experiment`): make the "
        "dataset if needed, train each stage of the method in order (finished stages are cached "
        "by a hash of their config and inputs), export the policy bundle, evaluate it, log the "
        "run to MLflow and register the bundle. key=value pairs override config keys, e.g. "
        "`stages.policy.params.n_layer=4 seed=1`.",
    ),
    Command(
        ("evaluate",),
        "roll a policy bundle out on its env: metrics, per-episode records, plots",
        _evaluate_args,
        _evaluate,
        "Evaluate MODEL (a local bundle folder, or an MLflow URI: models:/name@alias, "
        "models:/name/3, runs:/...) with batched rollouts on a gymnasium vector env. Unset "
        "options follow the bundle's evaluation config. Writes metrics.json, episodes.json/.csv "
        "and PNG plots (see docs/evaluation.md).",
    ),
    Command(
        ("models", "list"),
        "versions of the registered d2t2 models, their aliases and evaluations",
        _models_list_args,
        _models_list,
        "Registry at $MLFLOW_TRACKING_URI (default sqlite:///mlflow.db).",
    ),
    Command(
        ("models", "promote"),
        "point ALIAS of model NAME at VERSION (models:/NAME@ALIAS)",
        _models_promote_args,
        _models_promote,
    ),
    Command(
        ("worker",),
        "evaluate registered model versions that have no result yet",
        _worker_args,
        _worker,
        "Evaluate the versions of registered d2t2 models that have no result under the "
        "evaluation settings (episodes, parallel envs, seed; unset ones follow each version's "
        "training config), log one evaluation run per version and settings, and tag the "
        "version with the headline metrics. Reruns evaluate nothing new; a worker killed "
        "mid-evaluation is redone by the next one. See docs/tracking.md.",
    ),
    Command(
        ("sweep",),
        "Ray Tune sweep of an experiment's hyperparameters, tracked in MLflow",
        _sweep_args,
        _sweep,
        "Run the trials of a sweep file (sweeps/*.yaml, schema in docs/sweeps.md): one pipeline "
        "run per point and seed, stages the swept keys do not touch trained once and reused, "
        "every trial a child of the sweep's MLflow run; ends with the results table (mean +- "
        "s.e. per value) as Markdown, CSV and a plot. Exit 1 if a trial failed, 130 if "
        "interrupted (continue with --resume).",
    ),
)


def build_parser() -> argparse.ArgumentParser:
    from d2t2 import __version__

    parser = argparse.ArgumentParser(
        prog="d2t2",
        description=(
            "Offline RL training service: D2T2 and its baselines (BC, DT, VDT, IQL) on "
            "Minari datasets, tracked in MLflow, swept with Ray Tune."
        ),
    )
    parser.add_argument("--version", action="version", version=f"d2t2 {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for command in COMMANDS:
        *group, name = command.path
        if group:
            if group[0] not in groups:
                sub = top.add_parser(group[0], help=GROUPS[group[0]])
                groups[group[0]] = sub.add_subparsers(
                    dest=f"{group[0]}_command", metavar=f"{group[0].upper()}_COMMAND", required=True
                )
            where = groups[group[0]]
        else:
            where = top
        options = {"help": command.help, "description": command.description or command.help}
        if command.passthrough:
            # every token, --help included, is the handler's to parse
            options.update(add_help=False, prefix_chars="\0")
        p = where.add_parser(name, **options)
        if command.arguments is not None:
            command.arguments(p)
        p.set_defaults(handler=command.handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # argparse stops filling a nargs="*" positional at the first option, so key=value pairs
    # written after an option (`d2t2 data make gambling --episodes 3 steps=2`) come back as
    # leftovers: they are overrides too. Anything else is still an error.
    args, leftovers = parser.parse_known_args(argv)
    if leftovers:
        if hasattr(args, "overrides") and all(
            "=" in x and not x.startswith("-") for x in leftovers
        ):
            args.overrides = [*args.overrides, *leftovers]
        else:
            parser.error(f"unrecognized arguments: {' '.join(leftovers)}")
    return run_guarded(lambda: args.handler(args))


if __name__ == "__main__":
    sys.exit(main())
