"""``d2t2 fit``, ``d2t2 run`` and ``d2t2 sweep``: training one stage, one pipeline, a sweep."""

from __future__ import annotations

import argparse
import sys

from d2t2.cli.common import describe_metrics, echo, json_flag, print_json_last

# --- fit / run / evaluate --------------------------------------------------------------------


def fit_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("args", nargs=argparse.REMAINDER)


def fit(args: argparse.Namespace) -> int:
    from d2t2.fit import run_fit_cli

    return run_fit_cli(args.args)


def run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", metavar="EXPERIMENT", help="e.g. frozenlake-d2t2")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--smoke", action="store_true", help="a few steps per stage, a small dataset")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    json_flag(p)


def run(args: argparse.Namespace) -> int:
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


def sweep_args(p: argparse.ArgumentParser) -> None:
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
    json_flag(p)


def sweep(args: argparse.Namespace) -> int:
    from d2t2.sweep import load_sweep, run_sweep

    spec = load_sweep(args.sweep_file)  # every check of the file runs before Ray starts
    outcome = run_sweep(
        spec,
        address=args.address,
        resume=args.resume,
        fresh=args.fresh,
        max_concurrent=args.max_concurrent,
        echo=echo(args),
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
