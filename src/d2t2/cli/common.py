"""What every subcommand shares: ``--json`` output, progress lines, one line of metrics."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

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


def echo(args: argparse.Namespace) -> Callable[[str], None]:
    """Progress lines go to stderr when stdout is reserved for ``--json``."""
    return (lambda line: print(line, file=sys.stderr)) if args.json else print


def json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object as the last line"
    )
