"""What the diagnostics share: the bench run's folders and its tasks (``benchmarks/methods.py``),
and their ``--quick`` mode (a temporary folder and ``--smoke`` budgets: seconds, for
tests/test_benchmarks.py)."""

import importlib.util
import os
import sys
import tempfile
from pathlib import Path


def quick_mode() -> bool:
    """True when ``--quick`` is on the command line (it is removed from ``sys.argv``): the
    diagnostic then trains at ``--smoke`` budgets in a new temporary ``D2T2_HOME``. Call it
    before :func:`use_bench_home`."""
    if "--quick" not in sys.argv:
        return False
    sys.argv.remove("--quick")
    home = tempfile.mkdtemp(prefix="d2t2-diagnostic-quick-")
    os.environ.update(
        D2T2_HOME=home,
        MINARI_DATASETS_PATH=f"{home}/minari",
        MLFLOW_TRACKING_URI=f"sqlite:///{home}/mlflow.db",
    )
    return True


def use_bench_home(default: str = "/tmp/d2t2-bench") -> str:
    """Point the pipeline, Minari and MLflow at the bench run's folders (before d2t2 imports)."""
    home = os.environ.setdefault("D2T2_HOME", default)
    os.environ.setdefault("MINARI_DATASETS_PATH", f"{home}/minari")
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{home}/mlflow.db")
    import torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    return home


def bench_methods():
    """``benchmarks/methods.py`` as a module (TASKS, combo_overrides, evaluate_combo)."""
    spec = importlib.util.spec_from_file_location(
        "bench_methods", Path(__file__).resolve().parents[1] / "methods.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: what each task's table in docs/results.md reports first; FrozenLake's tasks the success rate
SCORES = {
    "pointmaze": "normalized_score_mean",
    "tailgate": "return_mean",
    "gambling": "return_mean",
}


def headline_score(task: str) -> str:
    """The metric the diagnostics print for ``task`` (a key of the evaluation's metrics)."""
    return SCORES.get(task, "success_rate")
