"""Wall time of a ``--smoke`` run on fresh folders, in process (the per-run overhead a test or
an install check pays; docs/benchmarks.md, "Threads and per-run overhead").

    python benchmarks/smoke_time.py EXPERIMENT [--repeats 2] [--quick]

In a fresh folder (``profile_run.fresh_home``), the MLflow store is migrated and the imports
warmed by one ``gambling-bc`` smoke run first; then each repeat deletes the stage cache and the
datasets and runs EXPERIMENT again. To time
another checkout, put its ``src`` first: ``PYTHONPATH=/path/to/checkout/src python ...``.
``--quick``: one repeat (tests/test_benchmarks.py).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from profile_run import fresh_home


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="one repeat")
    args = parser.parse_args()
    if args.quick:
        args.repeats = 1
    import torch

    import d2t2
    from d2t2.pipeline import run_pipeline

    torch.set_num_threads(1)
    times = []
    with fresh_home() as root:
        run_pipeline("gambling-bc", smoke=True, progress=False)
        for _ in range(args.repeats):
            shutil.rmtree(root / "home")
            shutil.rmtree(root / "minari")
            start = time.perf_counter()
            run_pipeline(args.experiment, smoke=True, progress=False)
            times.append(time.perf_counter() - start)
    where = Path(d2t2.__file__).parent
    print(f"{args.experiment} ({where}): " + ", ".join(f"{t:.1f} s" for t in times))


if __name__ == "__main__":
    main()
