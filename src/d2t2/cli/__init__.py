"""The ``d2t2`` command line: one table of subcommands (:data:`COMMANDS`).

Each entry names the subcommand, its help, the function that declares its arguments and its
handler. Parsers are cheap to build (``--help`` is instant); a handler imports what it needs only
when it runs. Expected errors (:class:`d2t2.errors.D2T2Error`) print one line on stderr and exit
with code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from d2t2.cli.data import (
    configs_list,
    configs_list_args,
    configs_show,
    configs_show_args,
    data_info,
    data_info_args,
    data_make,
    data_make_args,
)
from d2t2.cli.models import (
    evaluate,
    evaluate_args,
    models_list,
    models_list_args,
    models_promote,
    models_promote_args,
    worker,
    worker_args,
)
from d2t2.cli.training import fit, fit_args, run, run_args, sweep, sweep_args
from d2t2.errors import run_guarded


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
        data_info_args,
        data_info,
        "Describe a Minari dataset id or an .npz file of flat per-step arrays.",
    ),
    Command(
        ("data", "make"),
        "generate a local Minari dataset from a recipe",
        data_make_args,
        data_make,
        "Generate a local Minari dataset from a recipe (frozenlake, tailgate, pointmaze, "
        "gambling). Extra key=value pairs set recipe parameters, e.g. "
        "`d2t2 data make frozenlake p=0.6`.",
    ),
    Command(
        ("configs", "list"),
        "list configs, optionally of one kind",
        configs_list_args,
        configs_list,
    ),
    Command(
        ("configs", "show"),
        "print a config (--resolved: composed)",
        configs_show_args,
        configs_show,
    ),
    Command(
        ("fit",),
        "train one stage with LightningCLI (`d2t2 fit --help` lists its options)",
        fit_args,
        fit,
        passthrough=True,
    ),
    Command(
        ("run",),
        "run a named experiment end to end (dataset, every stage, bundle, evaluation)",
        run_args,
        run,
        "Run the pipeline of a named experiment (`d2t2 configs list experiment`): make the "
        "dataset if needed, train each stage of the method in order (finished stages are cached "
        "by a hash of their config and inputs), export the policy bundle, evaluate it, log the "
        "run to MLflow and register the bundle. key=value pairs override config keys, e.g. "
        "`stages.policy.params.n_layer=4 seed=1`.",
    ),
    Command(
        ("evaluate",),
        "roll a policy bundle out on its env: metrics, per-episode records, plots",
        evaluate_args,
        evaluate,
        "Evaluate MODEL (a local bundle folder, or an MLflow URI: models:/name@alias, "
        "models:/name/3, runs:/...) with batched rollouts on a gymnasium vector env. Unset "
        "options follow the bundle's evaluation config. Writes metrics.json, episodes.json/.csv "
        "and PNG plots (see docs/evaluation.md).",
    ),
    Command(
        ("models", "list"),
        "versions of the registered d2t2 models, their aliases and evaluations",
        models_list_args,
        models_list,
        "Registry at $MLFLOW_TRACKING_URI (default sqlite:///mlflow.db).",
    ),
    Command(
        ("models", "promote"),
        "point ALIAS of model NAME at VERSION (models:/NAME@ALIAS)",
        models_promote_args,
        models_promote,
    ),
    Command(
        ("worker",),
        "evaluate registered model versions that have no result yet",
        worker_args,
        worker,
        "Evaluate the versions of registered d2t2 models that have no result under the "
        "evaluation settings (episodes, parallel envs, seed; unset ones follow each version's "
        "training config), log one evaluation run per version and settings, and tag the "
        "version with the headline metrics. Reruns evaluate nothing new; a worker killed "
        "mid-evaluation is redone by the next one. See docs/tracking.md.",
    ),
    Command(
        ("sweep",),
        "Ray Tune sweep of an experiment's hyperparameters, tracked in MLflow",
        sweep_args,
        sweep,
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
