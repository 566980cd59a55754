"""What every benchmark script does with its result (docs/benchmarks.md): the JSON goes to
``--out`` or ``benchmarks/results/<name>`` (not in ``--quick`` unless ``--out`` is given: a smoke
run never overwrites a measurement), written atomically, and with ``--json`` it is also printed
as the last line. Not a script: ``tests/test_benchmarks.py`` lists it among the helpers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from d2t2.home import atomic_write_json

RESULTS = Path(__file__).resolve().parent / "results"


def run_facts(torch_threads: int) -> dict[str, Any]:
    """What a timing depends on besides the code: torch's version, its threads, the machine
    and the day (recorded beside every speed figure)."""
    import platform
    import time

    import torch

    return {
        "torch": torch.__version__,
        "torch_threads": torch_threads,
        "machine": platform.machine(),
        "date": time.strftime("%Y-%m-%d"),
    }


def write_result(result: dict[str, Any], name: str, args: argparse.Namespace) -> Path | None:
    """Write and print ``result`` as the options in ``args`` (``out``, ``quick``, ``json``) say;
    returns the file written, if any."""
    out = getattr(args, "out", None)
    path = None
    if out or not getattr(args, "quick", False):
        path = atomic_write_json(Path(out) if out else RESULTS / name, result)
        print(f"\nwrote {path}")
    if getattr(args, "json", False):
        print(json.dumps(result, default=str))
    return path
